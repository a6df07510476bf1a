# cffi has no pyproject key for its modules yet (python-cffi/cffi#55): this file only passes them.
from setuptools import setup

setup(cffi_modules=["piezod/_build.py:ffibuilder"])
