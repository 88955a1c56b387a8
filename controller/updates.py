"""The NMPC update variants: one record per variant, the one list of them.

settings.derivative (ControllerSettings), build_fmu.py --derivative, the C
core's build (core.codegen), the bench's --variants and the native FMU's
modelDescription all name an update; every one of them resolves the name
here (resolve), so a variant is described once, by what it computes.

Names.  A name says what the update does, left to right:

    exact, difference         C/GMRES of cgmres.py: F_U v by CasADi AD (exact)
                              or by Ohtsuka's forward differences (Python only)
    lean-<tangent>[-half]     the lean C/GMRES of nmpc/lean.py (tabulated
                              geometry, exact F, Gauss-Newton F_U v) whose time
                              tangent F_x xdot + F_t has its second-order term
                              by AD ("ad", exact), by a forward difference
                              ("difference") or not at all ("gauss-newton");
                              "-half": at the first ceil(N / 2) stages only
    lean-warm[-<interp><m>]   the difference tangent taken along the warm start
                              too: a defect correction carried across updates
                              (guarded: rolling.WARM_GUARD_*); "-linear<m>" /
                              "-cubic<m>": its second-order term computed at
                              every m-th stage only, interpolated between
                              (full stages where the window spans a kink)
    rti                       the real-time iteration of rti.py (one
                              Gauss-Newton SQP step per sample; Python mode 2,
                              the C core's update "rti")

The short codes of earlier builds ("lean-fdh", "lean-fwc4", ...) are aliases:
a file, an FMU or a command line that names one resolves to the same record
(resolve("lean-fwc4") is resolve("lean-warm-cubic4")).  Strings given by a
caller are kept as given (an FMU built as "lean-fwc4" still reports that);
compare updates by their records, never by their spelling.

Fields of a record (UpdateVariant): algorithm (which builder), tangent
(the time tangent's second-order term), tangent_stages, correction (how
GMRES's result updates U-dot), every / interpolation / kink_guard (the
second-order term at a subset of the stages), where it runs (python, core).
lean_options() turns a lean record into LeanCGMRESBuilder's arguments.
"""
from __future__ import annotations

from dataclasses import dataclass

__all__ = ["UpdateVariant", "VARIANTS", "resolve", "canonical", "names", "accepted_names", "is_warm",
           "same_update", "NATIVE_BENCH_VARIANTS", "PYTHON_BENCH_VARIANTS"]

ALGORITHMS = ("cgmres", "lean", "rti")
# the time tangent's second-order term (lean; nmpc.lean.TANGENTS' words):
# "exact" (by AD, forward over reverse), "difference" (a forward difference of
# a_z), "gauss-newton" (dropped); the measurement tangents "state" / "geometry"
# (AD along dx only / dG only) are builder options, not variants
TANGENTS = ("exact", "difference", "gauss-newton")
CORRECTIONS = ("plain", "warm-defect")
INTERPOLATIONS = ("linear", "cubic")


@dataclass(frozen=True)
class UpdateVariant:
    """One update algorithm.

    name: the canonical name (module docstring); aliases: earlier codes.
    algorithm: "cgmres" (cgmres.CGMRESBuilder), "lean"
        (nmpc.lean.LeanCGMRESBuilder) or "rti" (rti.RTIBuilder).
    jacobian: how F_U v is formed: "ad", "difference" (cgmres), "gauss-newton" (lean, rti).
    tangent: lean only, the time tangent's second-order term (TANGENTS).
    tangent_stages: "all", or "first-half" (the first ceil(N / 2) stages; Gauss-Newton after).
    correction: "plain" (GMRES warm-started at the previous U-dot) or
        "warm-defect" (tangent along the warm start too, GMRES for the
        correction dUdot: converges to the exact update's U-dot; the warm guard
        of rolling.py / rolling_core.c watches it).
    every: the second-order term at every m-th stage only (None: at every stage);
    interpolation: between those ("linear" between two, "cubic" through four);
    kink_guard: stages whose interpolation window spans a kink are computed in full.
    core: built by the C core, which RollingController runs (so also: runs in Python).
    summary: one line for tables and --help.
    """

    name: str
    aliases: tuple[str, ...]
    algorithm: str
    jacobian: str
    summary: str
    tangent: str | None = None
    tangent_stages: str = "all"
    correction: str = "plain"
    every: int | None = None
    interpolation: str | None = None
    kink_guard: bool = False
    core: bool = True

    def __post_init__(self):
        assert self.algorithm in ALGORITHMS, self
        assert (self.tangent in TANGENTS) == (self.algorithm == "lean"), self
        assert self.correction in CORRECTIONS and self.tangent_stages in ("all", "first-half"), self
        assert (self.every is None) == (self.interpolation is None), self
        assert self.interpolation in (None, *INTERPOLATIONS), self

    @property
    def python(self) -> bool:
        """RollingController runs it: a facade over the C core, so the same set as core."""
        return self.core

    @property
    def warm_guarded(self) -> bool:
        """A warm defect correction: the warm guard applies (params "warm_weight" is its omega)."""
        return self.correction == "warm-defect"

    @property
    def tabulated_geometry(self) -> bool:
        """The update looks the geometry up in the table built from p (lean, rti):
        p is compiled into the Python graph, and the C core builds the table."""
        return self.algorithm in ("lean", "rti")

    def lean_options(self) -> dict:
        """LeanCGMRESBuilder's keyword arguments for this variant (lean only)."""
        if self.algorithm != "lean":
            raise ValueError(f"{self.name!r} is not a lean update")
        return {"tangent": self.tangent,
                "half_horizon_tangent": self.tangent_stages == "first-half",
                "warm": self.warm_guarded, "every": self.every, "interpolation": self.interpolation,
                "kink_guard": self.kink_guard}


    def builder(self, model, n_horizon: int, kmax: int, bounded: bool = False, core: bool = False):
        """The builder of this update's CasADi graph: core=False as
        RollingController compiles it (p a last input; the lean and RTI
        graphs have model.p's geometry table compiled in and ignore it),
        core=True as the C core takes it (p at run time, the tabulated
        geometry as a further last input)."""
        if core and not self.core:
            raise ValueError(f"the C core has no update {self.name!r}; known: {', '.join(names('core'))}")
        if self.algorithm == "cgmres":
            from .nmpc.cgmres import CGMRESBuilder
            return CGMRESBuilder(model, n_horizon, kmax, bounded, "exact" if self.jacobian == "ad" else "difference",
                                 runtime_p=True)
        if self.algorithm == "rti":
            from .nmpc.rti import RTIBuilder
            return RTIBuilder(model, n_horizon, bounded, geometry_input=core)
        from .nmpc.lean import LeanCGMRESBuilder
        return LeanCGMRESBuilder(model, n_horizon, kmax, bounded, **self.lean_options(),
                                 **({"geometry_input": True} if core else {"runtime_p": True}))


def _lean(name, aliases, tangent, summary, **fields) -> UpdateVariant:
    return UpdateVariant(name, aliases, "lean", "gauss-newton", summary, tangent=tangent, **fields)


def _warm_every(interpolation: str, letter: str, every: int) -> UpdateVariant:
    return _lean(f"lean-warm-{interpolation}{every}", (f"lean-fw{letter}{every}",), "difference",
                 f"lean-warm with its second-order term at every {every}th stage, {interpolation} between",
                 correction="warm-defect", every=every, interpolation=interpolation, kink_guard=True)


VARIANTS: tuple[UpdateVariant, ...] = (
    UpdateVariant("exact", (), "cgmres", "ad", "C/GMRES, directional derivatives by CasADi AD (reference)"),
    UpdateVariant("difference", (), "cgmres", "difference", "C/GMRES, Ohtsuka's forward differences",
                  core=False),
    _lean("lean-ad", ("lean",), "exact", "lean C/GMRES, time tangent by AD"),
    _lean("lean-difference", ("lean-fd",), "difference", "lean C/GMRES, time tangent by a forward difference"),
    _lean("lean-gauss-newton", ("lean-gn",), "gauss-newton", "lean C/GMRES, time tangent Gauss-Newton too"),
    _lean("lean-ad-half", ("lean-h",), "exact", "lean-ad's tangent at the first half of the stages",
          tangent_stages="first-half"),
    _lean("lean-difference-half", ("lean-fdh",), "difference",
          "lean-difference's tangent at the first half of the stages", tangent_stages="first-half"),
    _lean("lean-warm", ("lean-fw",), "difference",
          "difference tangent along the warm start: warm defect correction (guarded)", correction="warm-defect"),
    *(_warm_every(kind, letter, m) for kind, letter in (("linear", "i"), ("cubic", "c")) for m in (2, 3, 4)),
    UpdateVariant("rti", (), "rti", "gauss-newton",
                  "real-time iteration: one Gauss-Newton SQP step per sample (mode 1 with this update; "
                  "the old spelling mode 2 is an alias)"),
)

_BY_NAME = {alias: v for v in VARIANTS for alias in (v.name, *v.aliases)}
assert len(_BY_NAME) == sum(1 + len(v.aliases) for v in VARIANTS), "a name is used twice"

# What the benches compare by default (canonical names; the native FMU's default is always added)
NATIVE_BENCH_VARIANTS = ("exact", "lean-ad", "lean-difference", "lean-difference-half", "lean-gauss-newton",
                         "lean-warm", "lean-warm-cubic3", "lean-warm-cubic4", "rti")
PYTHON_BENCH_VARIANTS = ("lean-ad", "lean-gauss-newton", "lean-warm")


def _where(v: UpdateVariant, where: str | None) -> bool:
    return where is None or getattr(v, where)


def resolve(name: str, where: str | None = None) -> UpdateVariant:
    """The record of an update name or alias; where = "python" / "core": only
    the variants that run there.  Unknown: ValueError listing the known names."""
    variant = _BY_NAME.get(name) if isinstance(name, str) else None
    if variant is None or not _where(variant, where):
        raise ValueError(f"unknown update {name!r}; known: {', '.join(names(where))} "
                         f"(earlier codes: {', '.join(a for v in VARIANTS if _where(v, where) for a in v.aliases)})")
    return variant


def canonical(name: str, where: str | None = None) -> str:
    """resolve(name).name."""
    return resolve(name, where).name


def names(where: str | None = None) -> tuple[str, ...]:
    """Canonical names (where: "python" / "core" / None = all)."""
    return tuple(v.name for v in VARIANTS if _where(v, where))


def accepted_names(where: str | None = None) -> tuple[str, ...]:
    """Canonical names and aliases: what a setting, a file or a command line may say."""
    return tuple(n for v in VARIANTS if _where(v, where) for n in (v.name, *v.aliases))


def is_warm(name: str) -> bool:
    """The update of this name is a warm defect correction (the warm guard applies)."""
    return resolve(name).warm_guarded


def same_update(a: str, b: str) -> bool:
    """Two names of one variant (a canonical name and its alias, or equal)."""
    return resolve(a) is resolve(b)
