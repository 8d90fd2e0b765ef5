"""The image filters the losses and the initialisation use, importable here as before.

They live in :mod:`vecsketch.imaging` (one home for the metrics, the flow and the atlas too);
this module only re-exports them under their old names:

- :func:`gaussian_blur` / :func:`gaussian_kernel1d`: separable Gaussian, edge-replicating borders.
- :func:`luminance`: :func:`vecsketch.imaging.luma` (Rec. 709 grey value of RGB images).
- :func:`gradient_magnitude`: central-difference gradient magnitude of a grey image.
"""

from __future__ import annotations

from vecsketch.imaging import gaussian_blur, gaussian_kernel1d, gradient_magnitude
from vecsketch.imaging import luma as luminance

__all__ = ["gaussian_kernel1d", "gaussian_blur", "luminance", "gradient_magnitude"]
