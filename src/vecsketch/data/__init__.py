"""Data the library needs for tests, examples and demos.

- :func:`shared_data_path`: locate the workplace's real clips (tests and benchmarks only).
- :func:`synthetic_clip`: a clip generated here with known ground-truth motion.
"""

from vecsketch.data.shared import shared_data_path
from vecsketch.data.synthetic import synthetic_clip

__all__ = ["shared_data_path", "synthetic_clip"]
