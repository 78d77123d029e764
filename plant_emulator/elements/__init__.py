"""The plant's elements around the one arm model (MuJoCo's model/data split, in float arrays).

Each element is one module here that declares itself once, at its end: its config section (plant.<name>),
its description, its enabled(section) check, its parameter and initial-state builders, in the registry
hil_core.plant_elements.ELEMENTS (which lists the hooks). The built-in elements:

    sensor       the wrist F/T sensor chain (sample-and-hold, bias + drift, low-pass, noise, LSB, range, latency)
    drive        the joint drives' torque response (2nd-order bandwidth, torque-constant error, ripple)
    joints       joint friction (Coulomb + viscous + Stribeck, stick/slip) and two-mass elasticity
    calibration  the true arm and part against the controller's model (lengths, joint offsets, surface)
    process      spindle vibration, wheel wear, drift of the grinding coefficients

A module gives `params(...)` (its parameters: a flat list of floats, the model's part), `initial_state(...)`
(its state: a flat list of floats, the data's part), index constants for both, and the functions the
physics kernel (plant_emulator/kernel.py) calls per sub-step. Those functions are plain Python over
indexable floats, free of Python objects, so the same source runs as the pure-Python reference (lists)
and compiled by numba (float64 arrays). An element switched off is not called at all.

A new element: its module here (section, builders, numeric functions, one `register` call), its import
below, and its calls in the kernel.
"""

# importing them registers them (hil_core.plant_elements.ELEMENTS loads this package on its first lookup)
from plant_emulator.elements import calibration, drive, joint, process, sensor  # noqa: F401
