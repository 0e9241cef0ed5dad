"""The test runner behind ``make test`` (and so CI): pytest, with exit 5 made a failure.

    python -m more.tools.run_tests            # fast tests only
    MORE_SLOW=1 python -m more.tools.run_tests  # slow ones too (CI=true does the same)

pytest exits 5 when it collected no test; a suite that ran nothing must never
pass, so that becomes exit 1 here. Lint (ruff) and types (mypy) run first, as
part of the suite.
"""

from __future__ import annotations

import subprocess
import sys

NO_TESTS_COLLECTED = 5


def main(argv: list[str]) -> int:
    for check in (["ruff", "check", "."], ["ruff", "format", "--check", "."], ["mypy", "."]):
        print(f"$ python -m {' '.join(check)}", flush=True)
        rc = subprocess.call([sys.executable, "-m", *check])
        if rc != 0:
            print(f"run_tests: {check[0]} failed (exit {rc})", file=sys.stderr)
            return rc
    rc = subprocess.call([sys.executable, "-m", "pytest", *argv])
    if rc == NO_TESTS_COLLECTED:
        print("run_tests: pytest collected no tests; that is a failure", file=sys.stderr)
        return 1
    return rc


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
