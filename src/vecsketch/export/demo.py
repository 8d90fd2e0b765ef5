"""Moved: :func:`demo_sketch` makes data, not an export; it lives in :mod:`vecsketch.data.demo`
(``vecsketch.data.demo_sketch``). This module keeps the old import path working."""

from vecsketch.data.demo import demo_sketch

__all__ = ["demo_sketch"]
