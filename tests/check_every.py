"""Opt-in: every certified layer certificate a test makes goes through the independent checker.

    SANDWICH_CHECK_EVERY=log.jsonl python -m pytest

Each certified ``certify_layer`` certificate (also those inside ``sj.margin`` and the branch and
bound) is saved to a temporary folder and checked by ``sandwich_check``; one JSON line per distinct
file goes to the log: the test, the file's sha256, ``holds`` and the checker's message. A test
that plants a bug in the prover (a mutant) should appear there with "fails"; any other line
without "holds" is a disagreement between the prover and the checker.
"""

import json
import os
import tempfile
from pathlib import Path

import sandwich_check
from sandwich_jax import _certify


def install(log: Path) -> None:
    seen = set()
    made = _certify.Certificate.__init__

    def init(self, *args, **kwargs):
        made(self, *args, **kwargs)
        if self.status != "certified" or "reach" not in (self.cell_boxes or {}):
            return
        with tempfile.TemporaryDirectory() as folder:
            try:
                self.save(folder)
            except Exception as e:  # noqa: BLE001 (a certificate the file cannot hold is logged, not raised)
                entry = {"holds": False, "message": f"not saved: {type(e).__name__}: {e}"}
            else:
                sha = json.loads((Path(folder) / "certificate.json").read_text())["sha256"]
                if sha in seen:
                    return
                seen.add(sha)
                v = sandwich_check.check(folder)
                entry = {"sha256": sha, "holds": v.holds, "message": v.message[:300], "seconds": round(v.seconds, 1)}
        entry["test"] = os.environ.get("PYTEST_CURRENT_TEST", "")
        with open(log, "a") as f:
            f.write(json.dumps(entry) + "\n")

    _certify.Certificate.__init__ = init
