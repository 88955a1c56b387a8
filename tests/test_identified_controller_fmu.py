"""Parameter model = 1 (identified) through both controller FMUs: the table in
resources/identified_model.csv, NSLQC on it equal to the library's, the
refusals at initialisation (NMPC, no table, a bad table) with a logged message."""
from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import extract, read_model_description
from fmpy.fmi1 import FMICallException
from fmpy.fmi2 import fmi2Error

from controller import ControllerSettings
from controller.core.compiled import find_compiler
from controller.fmu.native_build import IDENTIFIED_TABLE_NAME, build_native_controller_fmu
from controller.fmu.pythonfmu_build import build_controller_fmu
from controller.rolling import RollingController
from harness.master.fmu_instance import FmuInstance
from test_identified_controller import perturbed_rows, write_identified_csv

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="needs a C compiler (gcc)")

DT = 1e-3
STATES = ("theta", "psi0", "dtheta", "dpsi0")
NSLQC = dict(mode=0, q_theta=1e5, q_psi0=1.0, q_dtheta=1.0, q_dpsi0=1.0, r=1.0, t_end=4.0)


@pytest.fixture(scope="module")
def table_text(tmp_path_factory, model):
    return write_identified_csv(tmp_path_factory.mktemp("table") / "identified_model.json", perturbed_rows(model))


@pytest.fixture(scope="module")
def table_file(tmp_path_factory, table_text):
    path = tmp_path_factory.mktemp("table_file") / "identified_model.csv"
    path.write_text(table_text)
    return path


@pytest.fixture(scope="module", params=["native", "native-fmi3", "pythonfmu"])
def fmu_with_table(request, tmp_path_factory, table_file):
    out = tmp_path_factory.mktemp(request.param)
    if request.param == "pythonfmu":
        return build_controller_fmu(out, identified_table=table_file)
    return build_native_controller_fmu(out, identified_table=table_file, fmi_version=3 if "fmi3" in request.param else 2)


def with_resource(fmu: Path, folder: Path, text: str | None) -> Path:
    """A copy of the FMU whose resources/identified_model.csv is text (None: removed)."""
    folder.mkdir(parents=True, exist_ok=True)
    copy = folder / fmu.name
    with zipfile.ZipFile(fmu) as source, zipfile.ZipFile(copy, "w", zipfile.ZIP_DEFLATED) as target:
        for item in source.infolist():
            if item.filename != f"resources/{IDENTIFIED_TABLE_NAME}":
                target.writestr(item, source.read(item.filename))
        if text is not None:
            target.writestr(f"resources/{IDENTIFIED_TABLE_NAME}", text)
    return copy


class Controller:
    """One instance through the project's FMU driver (FMI 2.0 or 3.0); log records kept."""

    def __init__(self, fmu: Path, tmp: Path):
        unzipdir = extract(str(fmu), str(tmp / "unzipped"))
        md = read_model_description(unzipdir)
        self.driver = FmuInstance(unzipdir, "cs", "controller", "controller", description=md, unzipdir=unzipdir)
        self.fmu = self.driver.fmu
        self.driver.instantiate(logging_on=True)

    def errors(self):
        return [text for status, _, text in self.driver.records if status >= fmi2Error]  # fmi3Error is 3 too

    def get(self, name):
        return self.driver.get_values([name])[0]

    def initialize(self, **values):
        self.driver.setup_experiment(0.0)
        self.driver.enter_initialization()
        self.driver.set_values(values)
        self.driver.exit_initialization()

    def step(self, t, x):
        self.driver.set_values(dict(zip(STATES, x)))
        self.driver.do_step(t, DT)
        return self.get("u")


def test_model_is_an_integer_parameter_defaulting_to_simplified(fmu_with_table, tmp_path):
    md = read_model_description(str(fmu_with_table))
    variable = next(v for v in md.modelVariables if v.name == "model")
    assert (variable.type, variable.causality, int(variable.start)) in (("Integer", "parameter", 0),
                                                                        ("Int32", "parameter", 0))
    assert f"resources/{IDENTIFIED_TABLE_NAME}" in zipfile.ZipFile(fmu_with_table).namelist()


def test_identified_nslqc_through_the_fmu_gives_the_librarys_u(fmu_with_table, tmp_path, functions, table_text):
    ctrl = Controller(fmu_with_table, tmp_path)
    try:
        ctrl.initialize(model=1, **NSLQC)
        library = RollingController(functions, ControllerSettings(**NSLQC, model="identified"),
                                    identified_table=table_text)
        simplified = RollingController(functions, ControllerSettings(**NSLQC))
        rng = np.random.default_rng(3)
        differs = 0.0
        for i, t in enumerate(np.arange(0.0, 0.2, DT)):
            x = [0.01, 0.2, 0.0, 0.0] + rng.normal(0.0, 0.01, 4)
            u_fmu, (u_lib, info) = ctrl.step(t, x), library.step(t, x)
            assert u_fmu == pytest.approx(u_lib, rel=1e-12, abs=1e-12)
            assert ctrl.get("psi0_ref") == pytest.approx(info.psi0_ref, abs=1e-15)
            differs = max(differs, abs(u_lib - simplified.nslqc_law(t, x)))
        assert differs > 1.0  # the identified table is not the simplified model
    finally:
        ctrl.fmu.freeInstance()


def expect_exit_error(ctrl, match, **values):
    with pytest.raises(FMICallException) as caught:
        ctrl.initialize(**values)
    assert caught.value.status == fmi2Error  # fmi3Error = 3 as well
    assert any(match in text for text in ctrl.errors()), ctrl.errors()


def test_nmpc_with_the_identified_model_is_an_error_at_initialisation(fmu_with_table, tmp_path):
    ctrl = Controller(fmu_with_table, tmp_path)
    try:
        expect_exit_error(ctrl, "needs the simplified model", model=1, mode=1)
    finally:
        ctrl.fmu.freeInstance()


def _version(text):
    return text.replace("snake-identified-model/1", "snake-identified-model/2", 1)


def _nan(text):
    lines = text.splitlines()
    lines[4] = ",".join(["nan" if i == 6 else v for i, v in enumerate(lines[4].split(","))])
    return "\n".join(lines) + "\n"


def _descending(text):
    lines = text.splitlines()
    lines[2], lines[3] = lines[3], lines[2]
    return "\n".join(lines) + "\n"


@pytest.mark.parametrize("change, match", [
    (None, IDENTIFIED_TABLE_NAME),
    (_version, "not a snake-identified-model/1 table"),
    (_nan, "not finite"),
    (_descending, "strictly ascending"),
], ids=["missing", "version", "nan", "non-monotone"])
def test_a_missing_or_bad_table_is_an_error_with_a_message(fmu_with_table, tmp_path, table_text, change, match):
    fmu = with_resource(fmu_with_table, tmp_path / "fmu", None if change is None else change(table_text))
    ctrl = Controller(fmu, tmp_path)
    try:
        expect_exit_error(ctrl, match, model=1, **NSLQC)
    finally:
        ctrl.fmu.freeInstance()
    # the same FMU with model = 0 runs as before
    ctrl = Controller(fmu, tmp_path / "again")
    try:
        ctrl.initialize(**NSLQC)
        assert np.isfinite(ctrl.step(0.0, [0.01, 0.2, 0.0, 0.0]))
    finally:
        ctrl.fmu.freeInstance()
