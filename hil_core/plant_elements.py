"""Plant elements (`plant.<element>`): the emulated hardware's imperfections around the one arm model.

Each element registers once, in its own module (plant_emulator/elements/: sensor, drive, joint,
calibration, process):

    ELEMENTS.register("sensor", section=SensorConfig, description="...", enabled=enabled,
                      params=params, n_params=N_PARAMS, initial_state=initial_state, data_slot="ss",
                      kernel_order=2, check=check)

  name         its config key, plant.<name> (the section is validated with every config, on or off)
  section      its pydantic section (defaults: the element is off, the ideal plant)
  description  one line for `grind elements` and the docs
  enabled      enabled(section) -> bool: does it change anything (the physics kernel skips it when off)
  hooks of an element with a part in the physics kernel (plant_emulator/kernel.py), all five together:
    params         params(section, cfg, timeline) -> its parameters, a flat list of n_params floats
    n_params       their number
    kernel_order   the place of its parameters in the kernel's parameter array (after the arm's and the
                   geometry's, by increasing kernel_order) and of its on/off switch (enabled) among the
                   geometry's: the kernel reads both at fixed offsets (kernel.py's DP0, JP0, ...; DRIVE_ON, ...)
    initial_state  initial_state(params, StartState) -> its state at the start, a flat list of floats
    data_slot      the plant data's attribute (and the kernel's argument) that holds that state
  check        optional, check(cfg) raises hil_core.config.ConfigError naming the key: cross-key checks

The plant's config section, its model's parameters and its data's state (plant_emulator/plant.py),
`grind elements` and the configuration reference read this registry; nothing else lists the elements.
The kernel's numeric code for an element is its own (it calls the element module's functions).
"""

from __future__ import annotations

from typing import NamedTuple

from protocol.registry import Registry, Variant

ELEMENTS = Registry("plant element", modules=("plant_emulator.elements",))

KERNEL_HOOKS = ("params", "n_params", "kernel_order", "initial_state", "data_slot")


class StartState(NamedTuple):
    """What an element's initial state may depend on: the arm at rest in its start pose."""

    q1: float  # rad, the true (link side) joint angles
    q2: float
    tau1: float  # Nm, the static load the drives deliver and the joints carry
    tau2: float
    fx: float  # N, the true contact force at the start (world frame)
    fy: float


def enabled(variant: Variant, section) -> bool:
    return bool(variant.hook("enabled")(section))


def kernel_elements() -> list[Variant]:
    """The elements with a part in the physics kernel, in their parameters' order (kernel_order)."""
    return sorted((v for v in ELEMENTS if v.hook("params") is not None), key=lambda v: v.hook("kernel_order"))


def check_registration(variant: Variant) -> None:
    """An element's kernel hooks come all together or not at all."""
    given = [h for h in KERNEL_HOOKS if variant.hook(h) is not None]
    if given and len(given) != len(KERNEL_HOOKS):
        missing = sorted(set(KERNEL_HOOKS) - set(given))
        raise ValueError(f"plant element {variant.name!r}: kernel hooks need {', '.join(missing)} too")
    if variant.hook("enabled") is None:
        raise ValueError(f"plant element {variant.name!r}: needs an enabled(section) hook")


def register(name: str, **kwargs) -> Variant:
    """ELEMENTS.register with the checks above."""
    v = ELEMENTS.register(name, **kwargs)
    try:
        check_registration(v)
    except ValueError:
        ELEMENTS.unregister(name)
        raise
    return v
