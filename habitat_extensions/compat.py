"""Make ``import habitat, habitat_baselines`` work where habitat_sim is absent; do nothing where it exists.

habitat-lab 0.3.320260507 imports magnum/habitat_sim at import time in exactly four module roots (listed in
``STUBBED_ROOTS`` with the reason). When ``habitat_sim`` cannot be found, a meta-path finder serves small
stand-ins for those roots (and their submodules) only; every other module, ``magnum`` and ``habitat_sim``
included, resolves normally. Names listed here behave like the originals where habitat uses them for real
(a decorator, two uuids); any other name raises an ImportError that says habitat_sim is missing.

Installed through ``cm2_habitat_compat.pth`` so it is active at interpreter start, before
``python -m habitat_baselines.run`` imports habitat, and in VectorEnv worker processes.
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import importlib.util
import sys
import types
from collections.abc import Callable
from typing import Any

from habitat_extensions import dlopen_flags


def _identity_perf_timing(name: str | None = None) -> Callable[[Callable], Callable]:
    """``add_perf_timing_func``: the original only logs timings to a RearrangeSim; return ``f`` unchanged."""

    def decorate(f: Callable) -> Callable:
        return f

    return decorate


def _needs_habitat_sim(what: str) -> Callable[..., Any]:
    def fail(*args: Any, **kwargs: Any) -> Any:
        raise ImportError(f"{what} needs habitat_sim, which is not installed")

    return fail


def _unavailable_class(name: str, **attrs: Any) -> type:
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        raise ImportError(f"{name} needs habitat_sim, which is not installed")

    return type(name, (), {"__init__": __init__, **attrs})


# Module -> (reason it is stubbed, {name: stand-in}). Roots are the modules habitat imports unguarded;
# the submodules listed are those that habitat-lab/baselines import names from outside the rearrange task.
STUBBED_ROOTS: dict[str, str] = {
    "habitat.tasks.rearrange": "imported by habitat/tasks/registration.py; its modules import magnum",
    "habitat.sims.habitat_simulator.object_state_machine": "imported by habitat/sims/habitat_simulator/__init__.py",
    "habitat.core.batch_rendering.env_batch_renderer": "imported by habitat/core/vector_env.py",
    "habitat.tasks.nav.instance_image_nav_task": "imported by habitat-baselines' DD-PPO resnet policy",
}
STUBBED_NAMES: dict[str, dict[str, Any]] = {
    "habitat.tasks.rearrange": {"_try_register_rearrange_task": lambda: None},
    # gym_wrapper decorates HabGymWrapper.step with it: it must return the function unchanged.
    "habitat.tasks.rearrange.rearrange_sim": {"add_perf_timing_func": _identity_perf_timing},
    "habitat.tasks.rearrange.utils": {
        "add_perf_timing_func": _identity_perf_timing,
        "write_gfx_replay": _needs_habitat_sim("write_gfx_replay"),
    },
    # habitat-baselines' evaluator reads this uuid for real.
    "habitat.tasks.rearrange.rearrange_sensors": {
        "GfxReplayMeasure": _unavailable_class("GfxReplayMeasure", cls_uuid="gfx_replay_keyframes_string")
    },
    "habitat.sims.habitat_simulator.object_state_machine": {
        "ObjectStateMachine": _unavailable_class("ObjectStateMachine")
    },
    "habitat.core.batch_rendering.env_batch_renderer": {
        "EnvBatchRenderer": _unavailable_class("EnvBatchRenderer")
    },
    # The DD-PPO policy reads this uuid to skip the sensor when absent.
    "habitat.tasks.nav.instance_image_nav_task": {
        "InstanceImageGoalSensor": _unavailable_class(
            "InstanceImageGoalSensor", cls_uuid="instance_imagegoal"
        ),
        "InstanceImageGoalHFOVSensor": _unavailable_class(
            "InstanceImageGoalHFOVSensor", cls_uuid="instance_imagegoal_hfov"
        ),
    },
}
STUB_MARKER = "__cm2_habitat_stub__"


def _stub_root(fullname: str) -> str | None:
    for root in STUBBED_ROOTS:
        if fullname == root or fullname.startswith(root + "."):
            return root
    return None


class _StubLoader(importlib.abc.Loader):
    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        module = types.ModuleType(spec.name)
        module.__dict__.update(STUBBED_NAMES.get(spec.name, {}))
        setattr(module, STUB_MARKER, True)
        module.__path__ = []  # a package, so the submodules habitat imports resolve to stubs too

        def __getattr__(attr: str) -> Any:
            # Names imported only to subclass, annotate or register (habitat-baselines' HRL skills) get an
            # inert class that fails when used.
            if attr.startswith("__"):
                raise AttributeError(attr)
            placeholder = _unavailable_class(attr)
            placeholder.__module__ = spec.name
            setattr(module, attr, placeholder)
            return placeholder

        module.__getattr__ = __getattr__  # type: ignore[attr-defined]
        return module

    def exec_module(self, module: types.ModuleType) -> None:
        return None


class HabitatSimAbsentFinder(importlib.abc.MetaPathFinder):
    """Serves the stubbed module roots; finds nothing else."""

    def find_spec(
        self, fullname: str, path: Any = None, target: Any = None
    ) -> importlib.machinery.ModuleSpec | None:
        if _stub_root(fullname) is None:
            return None
        return importlib.machinery.ModuleSpec(fullname, _StubLoader(), is_package=True)


def habitat_sim_available() -> bool:
    return importlib.util.find_spec("habitat_sim") is not None


def install() -> bool:
    """Install the finder when habitat_sim is absent. Returns True if it was installed (idempotent).

    Either way, guard the dlopen flags that habitat-sim's import leaves at RTLD_GLOBAL (see ``dlopen_flags``).
    """
    dlopen_flags.install()
    if any(isinstance(f, HabitatSimAbsentFinder) for f in sys.meta_path):
        return True
    if habitat_sim_available():
        return False
    sys.meta_path.insert(0, HabitatSimAbsentFinder())
    return True
