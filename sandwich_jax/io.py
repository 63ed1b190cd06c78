"""Files: a finished run back as a Report (``load_report``), the atomic writes every result
file goes through (the old file or the complete new one, never half), and ``code_version``, the
hash of the package's source files that a result's provenance records. The rest of a run folder's
rules (what is written, in which order, when a run is reused) is in ``sandwich_jax.results``.
"""

from ._fingerprint import code_version as code_version
from ._io import atomic_write_bytes as atomic_write_bytes, atomic_write_json as atomic_write_json, atomic_write_text as atomic_write_text
from .results import load_report as load_report

__all__ = ["atomic_write_bytes", "atomic_write_json", "atomic_write_text", "code_version", "load_report"]
