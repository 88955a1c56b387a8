"""Fixtures shared by the test modules (each defined once here).

``model`` and ``functions`` are built once per session: nothing changes them
after construction.  ``fmus`` is the project's plant FMU and pythonfmu
controller FMU for passive joint 5, built once per session (tests that need
other FMUs define a fixture of their own name, or override this one locally).
"""
import pytest

from fmu_src.model.snake_model import SnakeModel


@pytest.fixture(scope="session")
def model() -> SnakeModel:
    """The snake model with the paper's parameters (passive joint k = 5)."""
    return SnakeModel()


@pytest.fixture(scope="session")
def functions(model):
    """The controller's CasADi functions of ``model``."""
    from controller.model_functions import ModelFunctions
    return ModelFunctions.from_model(model)


@pytest.fixture(scope="session")
def fmus(tmp_path_factory):
    """(plant FMU, pythonfmu controller FMU) paths, k = 5, built once per session."""
    from test_harness_support import project_fmus
    return project_fmus(tmp_path_factory.getbasetemp() / "harness_fmus", k=5)
