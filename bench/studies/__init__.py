"""One-question studies, each beside the report it wrote."""
