"""SI units of both FMUs' variables, as FMI 2.0 UnitDefinitions (base-unit exponents).

One table for the plant's modelDescription.xml and the controller FMU's (whose
build copies it into the FMU's manifest, since the FMU may not import us)."""

UNIT_EXPONENTS = {
    "rad": {"rad": 1},
    "rad/s": {"rad": 1, "s": -1},
    "rad/s2": {"rad": 1, "s": -2},
    "m": {"m": 1},
    "m/s": {"m": 1, "s": -1},
    "m/s2": {"m": 1, "s": -2},
    "s": {"s": 1},
    "1/s": {"s": -1},
    "kg": {"kg": 1},
    "N.m": {"kg": 1, "m": 2, "s": -2},
    "N.m.s/rad": {"kg": 1, "m": 2, "s": -1, "rad": -1},
}
