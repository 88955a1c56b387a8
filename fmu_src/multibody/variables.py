"""The variables of ``SnakeMultibodyPlant.fmu``, in one place.

The build (``fmu_src/multibody/build.py``) writes these tables into the FMU's
manifest and the slave registers its variables from the manifest, in this
order (value references 0 .. n-1): INPUTS, STATE_OUTPUTS, CALCULATED_OUTPUTS,
then the parameters of ``snake_multibody_core.DEFAULTS``.  To add an output,
add a row here (and, if needed, the method on ``MultibodySnake``); to add a
parameter, add it to ``DEFAULTS`` and ``Params``.  Nothing else lists them:
the FMU's C front (fmu_src/pythonfmu/shim/) reads its table back from
modelDescription.xml.
"""

# name, unit, description
INPUTS = (
    ("u", "rad/s2", "roll acceleration command"),
    ("s_h", "m", "head position of the crawler gait, valid in [k*l0, 2*pi*r_c]"),
)

# name, unit, description, source.  The robot's state as the simplified model
# has it: outputs with a start value (initial = "exact", settable before
# initialisation only).  source: an attribute of MultibodySnake.
STATE_OUTPUTS = (
    ("theta", "rad", "passive joint deviation theta from its reference angle (0 = gait shape)", "theta"),
    ("psi0", "rad", "roll angle psi0 as commanded (integral of u)", "psi0"),
    ("dtheta", "rad/s", "passive joint rate", "dtheta"),
    ("dpsi0", "rad/s", "commanded roll rate", "dpsi0"),
)

# name, unit, description, source.  Computed from the robot after each step
# (initial = "calculated").  source: a method of MultibodySnake called without
# arguments, "method[i]" for item i of what it returns, or one of the slave's
# own (snake_multibody_plant_slave.SOURCES: "psi0_ref").
CALCULATED_OUTPUTS = (
    ("psi0_ref", "rad", "equilibrium roll angle psi0_d(s_h) of this robot (no gravity torque "
                        "about the passive axis at theta = 0)", "psi0_ref"),
    ("head_z", "m", "height of the head part's centre of mass (body centre line at rest: z = 0)", "head_z"),
    ("tail_slip", "m", "sideways displacement of the tail's centre of mass minus rolling without slip "
                       "-r0*(psi0 - psi0(start))", "tail_slip"),
    ("tail_drift", "m", "fore-aft (world X) displacement of the tail's centre of mass since the start",
     "tail_shift[1]"),
    ("servo_error", "rad", "largest servo tracking error over the servoed joints", "servo_error"),
)


def as_manifest() -> dict:
    """The tables as the manifest carries them (plain JSON)."""
    def rows(table, with_source):
        return [dict(name=r[0], unit=r[1], description=r[2], **({"source": r[3]} if with_source else {}))
                for r in table]
    return {"inputs": rows(INPUTS, False), "state_outputs": rows(STATE_OUTPUTS, True),
            "calculated_outputs": rows(CALCULATED_OUTPUTS, True)}
