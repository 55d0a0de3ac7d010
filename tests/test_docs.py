"""docs/ stays in step with the code that cites it: every "physics.md section N" in the sources
names a section docs/physics.md has, and every ``file.py::name`` the docs point at is defined there."""
import os
import re

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PHYSICS = os.path.join(ROOT, "docs", "physics.md")
CITING = ("fftmre", "bench", "tests", "examples")

# "docs/physics.md section 6", "(docs/physics.md\n    section 6)", "[docs/physics.md](docs/physics.md) section 3",
# "docs/physics.md sections 2-3"
_CITATION = re.compile(r"physics\.md\)?,?\s+sections?\s+(\d+(?:\.\d+)?)(?:\s*-\s*(\d+(?:\.\d+)?))?")
_HEADING = re.compile(r"^#{2,3} (\d+(?:\.\d+)?)[. ]", re.M)
_CODE_REF = re.compile(r"`([\w/]+\.py)::(\w+)`")


def _sources():
    for top in CITING:
        for base, dirs, files in os.walk(os.path.join(ROOT, top)):
            dirs[:] = [d for d in dirs if not d.startswith((".", "__"))]
            for f in files:
                path = os.path.join(base, f)
                if f.endswith(".py") and os.path.abspath(path) != os.path.abspath(__file__):
                    yield path
    yield os.path.join(ROOT, "README.md")


def _sections():
    return set(_HEADING.findall(open(PHYSICS, encoding="utf-8").read()))


def test_physics_has_numbered_sections():
    sections = _sections()
    assert {str(n) for n in range(1, 11)} <= sections, sorted(sections)


def test_every_citation_names_an_existing_section_of_docs_physics():
    sections = _sections()
    bad, seen = [], 0
    for path in _sources():
        text = open(path, encoding="utf-8").read()
        rel = os.path.relpath(path, ROOT)
        for m in re.finditer(r"physics\.md", text):
            line = text.count("\n", 0, m.start()) + 1
            if not text[:m.start()].endswith("docs/"):
                bad.append(f"{rel}:{line}: cites physics.md without its place, docs/physics.md")
        for m in _CITATION.finditer(text):
            seen += 1
            line = text.count("\n", 0, m.start()) + 1
            for n in filter(None, m.groups()):
                if n not in sections:
                    bad.append(f"{rel}:{line}: docs/physics.md has no section {n}")
    assert seen >= 5, "the citation pattern no longer finds the docstrings' citations"
    assert not bad, "\n".join(bad)


def test_code_named_in_the_docs_exists():
    refs = 0
    for doc in ("physics.md", "architecture.md"):
        text = open(os.path.join(ROOT, "docs", doc), encoding="utf-8").read()
        for path, name in _CODE_REF.findall(text):
            refs += 1
            src = os.path.join(ROOT, "fftmre", path)
            assert os.path.exists(src), f"docs/{doc} names {path}, which fftmre does not have"
            code = open(src, encoding="utf-8").read()
            assert re.search(rf"^\s*(def|class)\s+{name}\b|^{name}\s*=", code, re.M), \
                f"docs/{doc} names {path}::{name}, which is not defined there"
    assert refs >= 3
