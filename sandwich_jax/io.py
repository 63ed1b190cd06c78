"""Files: a finished run back as a Report (``load_report``), and the atomic writes every result
file goes through (the old file or the complete new one, never half). The rest of a run folder's
rules (what is written, in which order, when a run is reused) is in ``sandwich_jax.results``.
"""

from ._io import atomic_write_json as atomic_write_json, atomic_write_text as atomic_write_text
from .results import load_report as load_report

__all__ = ["atomic_write_json", "atomic_write_text", "load_report"]
