"""Build the compiled model kernels; everything else is declared in pyproject.toml."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "srtk_cli._puma560",
            sources=["srtk_cli/_puma560.c"],
            extra_compile_args=["-O3", "-std=c11", "-ffp-contract=off"],
        )
    ]
)
