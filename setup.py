"""The one compiled module, the field repair's loops (agent/_repair.pyx); everything else is in pyproject.toml.

``optional``: without a C compiler the install still succeeds and the planner runs the same numpy code (the same
answers, slower; `tests/agent/test_planner.py` says which one is in use)."""

from Cython.Build import cythonize
from setuptools import Extension, setup

setup(ext_modules=cythonize([Extension("voronav.agent._repair", ["agent/_repair.pyx"], optional=True,
                                       # no fused multiply-adds: the same bits as numpy's separate operations
                                       extra_compile_args=["-ffp-contract=off"])],
                            compiler_directives={"language_level": 3}))
