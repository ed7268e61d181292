"""Build of the compiled geometry kernels; everything else is declared in pyproject.toml.

The extension is optional: if it cannot be built (no C compiler), the package installs
without it and facefactor.geometry falls back to its NumPy paths (slower, same results).
"""

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext


class OptionalBuildExt(build_ext):
    """build_ext that warns instead of failing when the C compiler is missing or fails."""

    def run(self):
        try:
            super().run()
        except Exception as exc:  # noqa: BLE001 - any compiler failure means "no kernels"
            print(f"warning: facefactor's C kernels were not built ({exc}); using NumPy paths")

    def build_extension(self, ext):
        try:
            super().build_extension(ext)
        except Exception as exc:  # noqa: BLE001
            print(f"warning: facefactor's C kernels were not built ({exc}); using NumPy paths")


setup(
    ext_modules=[
        Extension(
            "facefactor.geometry._ckernels",
            sources=["src/facefactor/geometry/_ckernels.c"],
            extra_compile_args=["-O3"],
        )
    ],
    cmdclass={"build_ext": OptionalBuildExt},
)
