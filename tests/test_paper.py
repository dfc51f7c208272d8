"""workbench.paper: the one module of published reference numbers."""

from __future__ import annotations

import ast
import pathlib

import pytest

import workbench.paper as paper

PACKAGES = ("workbench", "estimation", "identification", "design", "experiments")


def test_paper_imports_no_package():
    """The bottom of the layer order: every package may import it, it imports none."""
    tree = ast.parse(pathlib.Path(paper.__file__).read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            imported.add((node.module or "").split(".")[0])
    assert not imported & set(PACKAGES)


@pytest.mark.parametrize(
    ("module", "name", "source"),
    [
        ("workbench.tracks", "TABLE5_SPEEDS_KMH", "TABLE5_SPEEDS_KMH"),
        ("workbench.tracks", "TABLE5_TARGET_MODES", "TABLE5_TARGET_MODES"),
        ("workbench.full_vehicle", "APPENDIX_A_FREQUENCIES_HZ", "APPENDIX_A_FREQUENCIES_HZ"),
        ("experiments.full_vehicle", "PAPER_TABLES", "ROAD_TEST_TABLES"),
        ("experiments.identify", "BENCHMARK_PUBLISHED", "BENCHMARK_PUBLISHED"),
        ("experiments.identify_report", "TABLE2_MAPE", "TABLE2_MAPE"),
    ],
)
def test_reexports_are_the_paper_objects(module, name, source):
    mod = __import__(module, fromlist=[name])
    assert getattr(mod, name) is getattr(paper, source)


def test_parameter_objects_are_built_from_the_tables():
    from identification.models import BOUCWEN_BENCHMARK_TRUE, SPENCER_1997
    from workbench.damper import TABLE1_CORRECTED, TABLE1_PRINTED
    from workbench.geometry import TABLE_B1
    from workbench.quarter_car import SECTION41_PRINTED, SECTION41_SWAPPED

    for k, v in paper.TABLE1.items():
        assert getattr(TABLE1_PRINTED, k) == v
    assert TABLE1_CORRECTED.A == -paper.TABLE1["A"]
    assert (TABLE1_PRINTED.i_min, TABLE1_PRINTED.i_max) == paper.CURRENT_LIMITS_A
    for k, v in paper.TABLE_B1_M.items():
        assert getattr(TABLE_B1, k) == v
    for k, v in paper.SECTION41.items():
        assert getattr(SECTION41_PRINTED, k) == v
    assert (SECTION41_SWAPPED.k_s, SECTION41_SWAPPED.k_t) == (
        paper.SECTION41["k_t"],
        paper.SECTION41["k_s"],
    )
    for k, v in paper.SPENCER_1997_SI.items():
        assert getattr(SPENCER_1997, k) == v
    for k, v in paper.BOUCWEN_BENCHMARK_TRUE_SI.items():
        assert getattr(BOUCWEN_BENCHMARK_TRUE, k) == v


def test_read_only_tables():
    with pytest.raises(TypeError):
        paper.TABLE1["A"] = 1187.3  # type: ignore[index]
