"""The build's one addition to pyproject.toml: the sweep and experiment files a user runs
by name (``plcql-experiments run paper/ablation_spread``, ``plcql-tune mpe_spread``) go
into the package as ``plcql_ray/_files/{experiments,tune_configs}``. In a checkout they
are read from the repository's folders (``plcql_ray.paths.shipped_roots``)."""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

SHIPPED = ("experiments", "tune_configs")


class BuildPyWithShippedFiles(build_py):
    def run(self):
        super().run()
        if self.editable_mode:  # an editable install reads the checkout's folders
            return
        root = Path(__file__).resolve().parent
        for folder in SHIPPED:
            for src in sorted((root / folder).glob("**/*.yaml")):
                dst = Path(self.build_lib, "plcql_ray", "_files", src.relative_to(root))
                self.mkpath(str(dst.parent))
                self.copy_file(str(src), str(dst))


setup(cmdclass={"build_py": BuildPyWithShippedFiles})
