"""A worker that only sleeps: lets the tests check that the suite's budget stops a running case."""
import json
import sys
import time

if __name__ == "__main__" and len(sys.argv) > 3 and sys.argv[1] == "_case":
    time.sleep(float(json.loads(sys.argv[3])["seconds"]))
