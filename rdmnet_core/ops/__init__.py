"""Point-cloud ops of the KPConv-FPN pipeline: canonical grid subsampling, radius neighbours, the 5-stage pyramid.

Pure numpy/scipy on CPU tensors, pure torch elsewhere (CUDA); both give the same bits.
"""
from .grid_subsample import grid_subsample
from .pyramid import Pyramid, PyramidError, build_cloud_pyramid, build_pyramid, stack_pyramids
from .radius_search import radius_search

__all__ = ["grid_subsample", "radius_search", "build_pyramid", "build_cloud_pyramid", "stack_pyramids", "Pyramid",
           "PyramidError"]
