"""The C grid kernels (worldsim/_ckernels.c). Optional: without a compiler the install
still succeeds and the kernels fall back to numba (see worldsim/kernels.py)."""

from setuptools import Extension, setup

setup(ext_modules=[Extension("worldsim._ckernels", ["worldsim/_ckernels.c"], optional=True,
                             extra_compile_args=["-O3", "-std=c99"])])
