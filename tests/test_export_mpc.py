"""Export of the QP-MPC to C through OSQP's code generation (issue 13, item d).

Reference: :class:`design.mpc.QPMPC` with the OSQP solver, stepped in Python on the
same recorded inputs (the quarter car's plant state and road along 20 s of sky-hook on
an ISO 8608 class B road at 20 km/h and on the torture track's square pits at 10 km/h).
The C is OSQP's embedded solver (vector updates: no polishing, no adaptive rho) behind
our generated QP vectors and current inversion, so the two agree to OSQP's tolerance,
not to rounding: the first move within ``U_TOL_KN`` and the current within 1e-4 A
wherever that force tolerance maps to less (the current is the force over the span).
OSQP's sources are patched (:func:`design.export.mpc.patch_osqp_sources`) and compiled
with the strict flags; the build of them as emitted, with the weaker flags they pass,
gives the same outputs bit for bit.
"""

from __future__ import annotations

import re
import shutil
import subprocess

import jax
import numpy as np
import pytest

import workbench  # noqa: F401
from design.export import find_gcc
from design.export import harness as export_harness
from design.export.codegen import ExportError
from design.export.harness import GCC_FLAGS, CController, c_inputs
from design.export.mpc import (
    GENERATED_EPS,
    OSQP_FLAGS,
    OSQP_HOST_FILES,
    OSQP_PATCHES,
    OSQP_VERSION,
    UNPATCHED_OSQP_FLAGS,
    compile_mpc,
    patch_osqp_sources,
)
from design.mpc import qp_mpc
from workbench.controllers import SkyHook
from workbench.host import simulate_host
from workbench.quarter_car import CALIBRATED, QuarterCar
from workbench.roads import SampledRoad, iso8608_gd, iso8608_white_noise
from workbench.simulate import FullStateObserver, simulate
from workbench.tracks import four_wheel_road, make_track

pytestmark = pytest.mark.skipif(
    find_gcc() is None, reason="gcc not found on PATH: the export tests compile the C with gcc"
)

DURATION_S = 20.0


ROADS = ("iso_b", "torture_pits")


@pytest.fixture(scope="module")
def controller():
    """The quarter car's QP-MPC (the control benchmark's weights, horizon 20, OSQP)."""
    plant = QuarterCar()
    return qp_mpc(
        plant, CALIBRATED, weights={"body_acc": 1.0}, force_weight=1e-7, horizon=20, solver="osqp"
    )


@pytest.fixture(scope="module")
def mpc(controller):
    """The controller compiled once with OSQP's generated solver (patched, strict flags)."""
    return controller, compile_mpc(controller, "qc_mpc")


@pytest.fixture(scope="module")
def records():
    """Plant state and road along 20 s of sky-hook, per road."""
    return sky_hook_records(DURATION_S)


def c_replays(module, records) -> dict:
    """``{road: outputs}`` of a freshly loaded module, the roads in :data:`ROADS` order."""
    return {road: module.run(c_inputs("quarter_car", records[road])) for road in ROADS}


@pytest.fixture(scope="module")
def replays(mpc, records):
    """The compiled MPC's outputs on each record (computed first, as a fresh library)."""
    return c_replays(mpc[1], records)


def sky_hook_records(duration_s: float) -> dict:
    """``{road: observations}``: the quarter car's state and road along ``duration_s`` of
    sky-hook on ISO 8608 class B (20 km/h) and on the torture pits (10 km/h)."""
    plant, dt = QuarterCar(), 1.0 / 2000.0
    iso = iso8608_white_noise(jax.random.PRNGKey(3), iso8608_gd("B"), 20 / 3.6, duration_s, dt)
    pits = four_wheel_road(make_track("torture_pits"), 2.8, 10.0, duration_s, dt)
    n = min(iso.values.shape[0], pits.values.shape[0])
    roads = {
        "iso_b": SampledRoad(iso.values[:n], dt),
        "torture_pits": SampledRoad(pits.values[:n, 0], dt),
    }
    out = {}
    for name, road in roads.items():
        traj = simulate(plant, CALIBRATED, SkyHook(), road, duration_s)
        obs = export_harness.record_observations(plant, CALIBRATED, FullStateObserver(), traj, road)
        out[name] = jax.tree_util.tree_map(np.asarray, obs)
    return out


@pytest.mark.parametrize("road", ROADS)
def test_osqp_generated_mpc_replay_matches_python(mpc, records, replays, road):
    ctrl, _ = mpc
    obs = records[road]
    n = obs.x.shape[0]
    assert n == round(DURATION_S * 400)
    state = ctrl.init(ctrl.plant, ctrl.params)
    u_py, f_py = np.zeros(n), np.zeros(n)
    for k in range(n):  # the step reads the state and the road only
        state, u = ctrl.step(state, obs._replace(x=obs.x[k], road=obs.road[k]), None)
        u_py[k], f_py[k] = float(u), state["u"][0]
    assert state["fallbacks"] == 0
    out = replays[road]
    assert out["solved"].all()
    # the first move [kN]: the generated OSQP stops at residuals of GENERATED_EPS (the
    # QP's Hessian is scaled to a unit diagonal, its smallest eigenvalue bounds the
    # error's growth); the Python step's is polished (the exact solution)
    lam = float(np.linalg.eigvalsh(ctrl.model.H)[0])
    u_tol_kn = 4 * GENERATED_EPS / lam
    du = np.abs(out["force_kn"][:, 0] - f_py)
    assert np.max(du) <= u_tol_kn, (np.max(du), u_tol_kn)
    # the current is i_gain * force / span: within 1e-4 A wherever the force tolerance
    # maps to less than that, and within the mapped tolerance everywhere
    # a span at or below span_tol (the damper at rest) gives I_min in both
    span = np.abs(out["span_n"][:, 0])
    live = span > float(ctrl.model.span_tol[0])
    sens = float(ctrl.model.i_gain[0]) / np.where(live, span, np.inf)
    err = np.abs(out["current_a"][:, 0] - u_py)
    assert np.all(err[~live] == 0.0)
    assert np.all(err <= u_tol_kn * sens + 1e-12)
    # and within 1e-4 A on every step (measured: 9.2e-6 A on ISO B, 4.6e-5 A on the pits;
    # at the Python setting's 1e-7, 11 and 20 of the 8000 steps were over, up to 2.4e-3 A)
    assert np.max(err) <= 1e-4, (np.argmax(err), np.max(err))
    print(road, "max |du| kN", np.max(du), "max err A", np.max(err))
    assert np.ptp(u_py) > 1.0  # the record exercises the current's range


def test_osqp_generated_mpc_in_the_host_loop(mpc, records):
    """The compiled MPC as a host-loop controller: 0.5 s of the ISO B road, RMS body
    acceleration within 0.5 % of the Python QP-MPC's."""
    ctrl, module = mpc
    road = SampledRoad(np.asarray(records["iso_b"].road).reshape(-1), 1 / 400, extend=True)
    runs = {
        name: simulate_host(
            QuarterCar(), CALIBRATED, c, road, 0.5, observer=FullStateObserver()
        ).trajectory
        for name, c in (("c", CController(module, "quarter_car")), ("py", ctrl))
    }
    ref = float(np.sqrt(np.mean(np.asarray(runs["py"].signals["body_acc"]) ** 2)))
    got = float(np.sqrt(np.mean(np.asarray(runs["c"].signals["body_acc"]) ** 2)))
    assert abs(got - ref) <= 5e-3 * ref, (got, ref)


def test_our_mpc_sources_pass_the_strict_flags(mpc):
    """Our wrapper and OSQP's patched sources, every file, are compiled with the issue's
    flags, none switched off."""
    _, module = mpc
    strict = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2")
    assert tuple(GCC_FLAGS) == strict and tuple(OSQP_FLAGS) == strict
    assert not any(f.startswith("-Wno-") for f in OSQP_FLAGS)
    assert (module.folder / "qc_mpc.o").exists()
    osqp = module.folder / "osqp"
    sources = [*osqp.glob("src/*.c"), osqp / "qc_mpc_workspace.c"]
    assert len(sources) > 10
    # the folder holds no other source: OSQP's demo main, its Python extension (C++)
    # and their build files are gone
    others = {f.name for f in module.folder.rglob("*") if f.suffix in {".c", ".cpp", ".py"}}
    assert others == {f.name for f in sources} | {"qc_mpc.c", "qc_mpc_driver.c"}
    assert not any((osqp / name).exists() for name in OSQP_HOST_FILES)
    for src in sources:
        assert (module.folder / f"osqp_{src.stem}.o").exists(), src
        assert "#pragma GCC diagnostic" not in src.read_text(encoding="utf-8"), src
    # the patched text is there; patching it again fails (the emitted text is gone)
    assert "(void)line_number;" in (osqp / "src" / "error.c").read_text(encoding="utf-8")
    before = {f: f.read_bytes() for f in sources}
    with pytest.raises(ExportError, match=f"written for OSQP {re.escape(OSQP_VERSION)}"):
        patch_osqp_sources(osqp, "qc_mpc_")
    assert {f: f.read_bytes() for f in sources} == before


def test_unpatched_osqp_sources_fail_the_strict_flags_and_the_patches_fail_loudly(mpc, tmp_path):
    """OSQP's sources as emitted give the diagnostics the patches fix; a changed text
    (as from another OSQP) raises, naming the file and the expected text."""
    gcc = find_gcc()
    ctrl, _ = mpc
    folder = tmp_path / "osqp"
    ctrl.init(ctrl.plant, ctrl.params)["osqp"].codegen(
        str(folder), parameters="vectors", prefix="qc_mpc_", force_rewrite=True
    )
    inc = ["-I", "inc/public", "-I", "inc/private", "-I", "."]
    diagnostics = {}
    for src in ("src/error.c", "src/auxil.c", "src/kkt.c", "src/csc_utils.c", "qc_mpc_workspace.c"):
        res = subprocess.run(
            [gcc, *GCC_FLAGS, *inc, "-c", src, "-o", "/dev/null"],
            cwd=folder,
            capture_output=True,
            text=True,
            check=False,
        )
        assert res.returncode != 0, src
        diagnostics[src] = res.stderr.count("error:")
    assert diagnostics == {
        "src/error.c": 6,
        "src/auxil.c": 1,
        "src/kkt.c": 2,
        "src/csc_utils.c": 3,
        "qc_mpc_workspace.c": 3,
    }
    assert {p.path for p in OSQP_PATCHES} == {
        "src/error.c",
        "src/auxil.c",
        "src/kkt.c",
        "src/csc_utils.c",
    }
    kkt = folder / "src" / "kkt.c"
    kkt.write_text(kkt.read_text(encoding="utf-8").replace("param2_sc;}", "param2_sc; }"))
    before = (folder / "src" / "error.c").read_text(encoding="utf-8")
    with pytest.raises(ExportError, match=r"kkt\.c with the text to patch .*_kkt_shifts_param2"):
        patch_osqp_sources(folder, "qc_mpc_")
    assert (folder / "src" / "error.c").read_text(encoding="utf-8") == before  # nothing written
    ws = folder / "qc_mpc_workspace.c"
    ws.write_text(ws.read_text(encoding="utf-8").replace("  -1,\n};", "  -1,\n  0,\n};", 1))
    with pytest.raises(ExportError, match=r"qc_mpc_workspace\.c without the expected initialiser"):
        patch_osqp_sources(folder, "qc_mpc_")


def test_patched_strict_build_equals_the_unpatched_one_bit_for_bit(mpc, records, replays, tmp_path):
    """OSQP's sources as emitted, compiled with the weaker flags they pass, give every
    output of the patched strict build, bit for bit, on both records (float64)."""
    ctrl, module = mpc
    ref = compile_mpc(ctrl, "qc_mpc", patch_osqp=False)
    assert "-Wall" not in UNPATCHED_OSQP_FLAGS
    ref_out = c_replays(ref, records)
    assert module.program.precision == "float64"
    for road in ROADS:
        for name, got in replays[road].items():
            want = ref_out[road][name]
            assert got.dtype == want.dtype and got.shape == want.shape, (road, name)
            assert got.tobytes() == want.tobytes(), (road, name)
    # the two builds' sources differ by the patches alone (and OSQP's time stamps)
    emitted = tmp_path / "osqp"
    shutil.copytree(ref.folder / "osqp", emitted)
    assert len(patch_osqp_sources(emitted, "qc_mpc_")) == len(OSQP_PATCHES) + 3
    files = sorted(f.relative_to(emitted) for f in emitted.rglob("*") if f.is_file())
    assert files == sorted(
        f.relative_to(module.folder / "osqp")
        for f in (module.folder / "osqp").rglob("*")
        if f.is_file()
    )

    def text(path):
        return re.sub(r"autogenerated by OSQP on .*", "", path.read_text(encoding="utf-8"))

    for f in files:
        assert text(emitted / f) == text(module.folder / "osqp" / f), f


@pytest.mark.parametrize("eps", [0.0, -1e-9, 1e-2, float("nan"), float("inf"), True, "1e-9"])
def test_a_bad_generated_tolerance_is_refused_before_anything_is_written(mpc, tmp_path, eps):
    ctrl, _ = mpc
    folder = tmp_path / "out"
    with pytest.raises(ExportError, match=r"compile_mpc: eps = .* allowed: \(0, 1e-3\]"):
        compile_mpc(ctrl, "qc_mpc", folder, eps=eps)
    assert not folder.exists()
