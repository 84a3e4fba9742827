"""cm2-habitat: CM2 (Georgakis et al., CVPR 2022) as a habitat-lab / habitat-baselines plugin.

Metadata lives in pyproject.toml; this file only adds the start-up hook ``cm2_habitat_compat.pth`` to the
root of site-packages, for regular and editable installs alike.
"""

from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.editable_wheel import editable_wheel

PTH_NAME = "cm2_habitat_compat.pth"
# Runs at interpreter start (also in VectorEnv workers): stubs habitat's four habitat_sim-only modules
# when habitat_sim is absent, and does nothing when it is installed.
PTH_LINE = "import habitat_extensions.compat as _c; _c.install()\n"


def _write_pth(directory: str) -> str:
    target = Path(directory) / PTH_NAME
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_text(PTH_LINE)
    return str(target)


class BuildPyWithPth(build_py):
    def run(self) -> None:
        super().run()
        if not getattr(self, "editable_mode", False):
            _write_pth(self.build_lib)

    def get_outputs(self, include_bytecode: bool = True) -> list[str]:
        outputs = super().get_outputs(include_bytecode)
        if getattr(self, "editable_mode", False):
            return outputs
        return [*outputs, str(Path(self.build_lib) / PTH_NAME)]


class EditableWheelWithPth(editable_wheel):
    # The unpacked editable wheel's root becomes site-packages; setuptools writes namespace .pth files there too.
    def _install_namespaces(self, installation_dir, pth_prefix):  # type: ignore[no-untyped-def]
        super()._install_namespaces(installation_dir, pth_prefix)
        _write_pth(installation_dir)


setup(cmdclass={"build_py": BuildPyWithPth, "editable_wheel": EditableWheelWithPth})
