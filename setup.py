"""Copies the top-level OpenCL sources (cl/) into the package at build time.

The kernels live in cl/ so that they read as a unit of their own; a wheel must carry them
inside volsplat_cl/ so that a non-editable install finds them (runtime.find_cl_dir).
"""
import pathlib
import shutil

from setuptools import setup
from setuptools.command.build_py import build_py


class BuildPyWithKernels(build_py):
    def run(self):
        super().run()
        src = pathlib.Path(__file__).parent / "cl"
        dst = pathlib.Path(self.build_lib) / "volsplat_cl" / "cl"
        dst.mkdir(parents=True, exist_ok=True)
        for f in sorted(src.iterdir()):
            if f.suffix in (".cl", ".h"):
                shutil.copy2(f, dst / f.name)


setup(cmdclass={"build_py": BuildPyWithKernels})
