"""Build of the compiled rules (``npcs.rules._rules``); everything else is in pyproject.toml."""

import importlib.util
import os
from pathlib import Path

from setuptools import setup
from setuptools.command.build_ext import build_ext

_spec = importlib.util.spec_from_file_location("npcs_rules_build", Path(__file__).parent / "src/npcs/rules/build.py")
assert _spec is not None and _spec.loader is not None
rules_build = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(rules_build)


class BuildRules(build_ext):
    """build_ext that records, beside the module, which sources it was built from."""

    def run(self) -> None:
        digest = rules_build.write_hash()
        super().run()
        for ext in self.extensions:
            out = Path(self.get_ext_fullpath(ext.name)).parent
            out.mkdir(parents=True, exist_ok=True)
            rules_build.mark_built(out, digest)


os.chdir(Path(__file__).parent)
setup(ext_modules=rules_build.extensions(), cmdclass={"build_ext": BuildRules})
