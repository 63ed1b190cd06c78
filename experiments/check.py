"""Check a certificate file with the independent checker (docs/design.md section 13).

    python experiments/check.py FOLDER

FOLDER holds certificate.json and certificate.npz (``Certificate.save``, ``experiments/margin.py``)
and, for a margin, its summary.json with the counterexample. Prints "holds: ..." (exit 0), or the
first check that fails or "cannot check: ..." (exit 1); a folder it cannot read exits 2. Imports
neither JAX nor sandwich_jax: it runs in a Python with only NumPy.
"""

from __future__ import annotations

import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path[:0] = [str(HERE), str(HERE.parent)]  # the scripts' helpers, and the checker from this checkout, installed or not

from _args import parser as one_line_parser  # noqa: E402  (the scripts' parser: a bad argument is one line, exit 2; no JAX)

import sandwich_check  # noqa: E402


def main(argv=None) -> int:
    parser = one_line_parser("check.py", __doc__)
    parser.add_argument("folder", help="the folder with certificate.json and certificate.npz")
    args = parser.parse_args(argv)
    try:
        verdict = sandwich_check.check(args.folder)
    except sandwich_check.BadInput as e:
        print(f"check.py: error: {e}", file=sys.stderr)
        return 2
    print(verdict.message)
    return 0 if verdict.holds else 1


if __name__ == "__main__":
    sys.exit(main())
