"""Data the library needs for tests, examples and demos.

- :func:`shared_data_path`: locate the workplace's real clips (tests and benchmarks only).
- :func:`synthetic_clip`: a clip generated here with known ground-truth motion.
- :func:`demo_sketch`: a hand-made sketch video that follows a synthetic clip's object.
"""

from vecsketch.data.demo import demo_sketch
from vecsketch.data.shared import shared_data_path
from vecsketch.data.synthetic import synthetic_clip

__all__ = ["demo_sketch", "shared_data_path", "synthetic_clip"]
