"""Experiment kind ``tuning``: a short run end to end, its gains.json round trip through
``from_gains``, and the errors for bad input (bounds, start, names, weights, seeds) and
for a diverging run."""

from __future__ import annotations

import dataclasses
import json
import math
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from design.tuning import ClosedLoopProblem, Objective, TuningSpace, adam_tune, lbfgsb_tune
from experiments.cli import parse_config, run_config
from experiments.config import ConfigError
from experiments.controllers import BuildContext, apply_gains, build_controller
from experiments.full_vehicle import run_batch
from experiments.plants import build_full_vehicle
from experiments.registry import load_kinds
from experiments.tuning import build_tuning
from identification.params import BoundsError
from tests.conftest import assert_allclose, tuning_central_differences
from workbench.attitude import MixedController
from workbench.full_vehicle import SECTION22_LINEAR, SUV_DEFAULT, FullVehicle
from workbench.roads import kmh_to_ms
from workbench.simulate import closed_loop
from workbench.tracks import four_wheel_road, make_track, white_noise_road
from workbench.validate import ParameterError

# The same case as tests/test_tuning_surrogates.py's closed-loop problem (0.5 s, two
# roads, peak + RMS body acceleration, L^8): equal setups share one compiled loop.
CONFIG = """
kind = "tuning"
duration_s = 0.5
tuning_seeds = 2
tuning_seed = 1
eval_seeds = 2
eval_seed = 11
grid_n_rho = 2
grid_n_mu = 2
start = {{ rho = 0.6, mu = 0.3 }}
{extra}
[objective]
peak_body_acc = 1.0
rms_body_acc = 1.0
peak_order = 8.0
{objective}
[optimiser]
steps = 3
learning_rate = 0.5
{optimiser}
[plant]
type = "full_vehicle"
damper = "section22_linear"

[[controllers]]
name = "combined"
type = "mixed"
theta_threshold_deg = 0.1
phi_threshold_deg = 0.1
"""


def write(tmp_path, name="tune", extra="", objective="", optimiser=""):
    p = tmp_path / f"{name}.toml"
    text = CONFIG.format(extra=extra, objective=objective, optimiser=optimiser)
    p.write_text(textwrap.dedent(text))
    return p


@pytest.fixture(scope="module")
def tuned(tmp_path_factory):
    load_kinds()
    tmp = tmp_path_factory.mktemp("tuning")
    path = write(tmp)
    res = run_config(path, tmp / "out")
    gains = json.loads((tmp / "out" / "tune" / "gains.json").read_text())
    return path, res, gains, tmp


def test_tuning_run_writes_gains_and_counts_simulations(tuned):
    """Three Adam steps on two roads: six gradient runs; the grid 2 x 2 x 2 seeds; the
    gains file names type, values inside their bounds, objective on both seed sets,
    the roads, the config's hash and a commit."""
    _, res, gains, _ = tuned
    assert gains["controller"] == "mixed"
    assert set(gains["values"]) == {"rho", "mu"}
    for k, v in gains["values"].items():
        lo, hi = gains["bounds"][k]
        assert lo < v < hi
    assert gains["optimiser"]["n_simulations"] == 6
    assert gains["optimiser"]["diverged"] is False
    assert gains["roads"]["tuning_seeds"] == [1, 2] and gains["roads"]["eval_seeds"] == [11, 12]
    assert len(gains["config_sha256"]) == 64 and gains["git_commit"]
    assert math.isfinite(gains["objective_eval_seeds_exact"])
    assert res.metrics["tuned"]["objective"] == gains["objective_eval_seeds_exact"]
    assert "| grid argmin on the tuning seeds |" in res.report_md
    assert "0.750" in res.report_md  # 6 gradient runs / (2 x 2 x 2) grid runs
    assert set(res.metrics) == {
        "tuned",
        "start",
        "grid_argmin_tuning_seeds",
        "grid_best_eval_seeds",
    }


def test_closed_loop_gradient_matches_central_differences(tuned):
    """Reverse mode through the closed loop's ``lax.scan`` (per road, then the mean) on
    the kind's own problem, against central differences of the smooth objective in the
    optimiser's coordinates (h = 1e-5) at width scale 1: 1e-5 relative; forward mode
    and checkpointed reverse mode equal to reverse mode to 1e-9 and 1e-10. Counts: two
    gradient runs and eight forward runs."""
    path, _, _, _ = tuned
    setup = build_tuning(*parse_config(path))
    prob, roads = setup.problem, setup.tuning_roads
    u = prob.space.to_u([0.6, 0.3])
    loss, g, se = prob.value_and_grad(u, 1.0, roads)
    fd = tuning_central_differences(prob, u, 1.0, roads)
    print(f"loss {loss:.6f}, grad {g}, fd {fd}, standard error {se}")
    assert_allclose(g, fd, rtol=1e-5)
    assert prob.n_simulations == 2 + 8 and prob.n_gradient_runs == 2
    assert np.all(np.isfinite(se)) and np.all(se > 0)
    # Forward mode (one tangent per parameter) gives the same gradient to rounding.
    fwd = dataclasses.replace(prob, gradient="forward", n_simulations=0, n_gradient_runs=0)
    loss_f, g_f, se_f = fwd.value_and_grad(u, 1.0, roads)
    assert_allclose(loss_f, loss, rtol=1e-13)
    assert_allclose(g_f, g, rtol=1e-9)
    assert_allclose(se_f, se, rtol=1e-7)
    # Reverse mode through checkpointed blocks of 37 periods (200 periods: five blocks
    # and a remainder) gives the plain gradient.
    ck = dataclasses.replace(prob, checkpoint_every=37, n_simulations=0, n_gradient_runs=0)
    loss_c, g_c, _ = ck.value_and_grad(u, 1.0, roads)
    assert_allclose(loss_c, loss, rtol=1e-12)
    assert_allclose(g_c, g, rtol=1e-10)
    with pytest.raises(ParameterError, match="gradient = 'sideways'; allowed: reverse, forward"):
        dataclasses.replace(prob, gradient="sideways")


def test_gains_round_trip_reproduces_the_reported_objective(tuned):
    """A [[controllers]] table with from_gains, built by the registry and simulated by the
    batched runner on the evaluation roads, gives the reported exact objective (peak +
    RMS body acceleration, mean over the two unseen seeds) to rounding (1e-12)."""
    path, res, gains, _ = tuned
    veh, _ = build_full_vehicle(*parse_config(path))
    table = {
        "name": "tuned",
        "type": "mixed",
        "from_gains": "out/tune/gains.json",
        "rho": 0.7,
        "mu": 0.1,
        "theta_threshold_deg": 0.1,
        "phi_threshold_deg": 0.1,
        "eq7": "principle",
        "i_min_a": 0.0,
        "i_max_a": 3.0,
    }
    ctrl = build_controller(table, BuildContext("full_vehicle", veh, str(path), "controllers[0]"))
    assert isinstance(ctrl, MixedController)
    assert ctrl.rho == gains["values"]["rho"] and ctrl.mu == gains["values"]["mu"]
    roads = [white_noise_road(s, 0.5, 1e-3, rms_m=5e-3) for s in (11, 12)]
    plant = FullVehicle.for_params(veh, signal_set="body_acc")
    keys = [jax.random.PRNGKey(0)] * 2
    sig = run_batch(plant, [veh] * 2, [ctrl] * 2, roads, keys, None, 0.5, 400.0, 2000.0)
    acc = sig["body_acc"]
    j = np.mean(np.max(np.abs(acc), axis=1) + np.sqrt(np.mean(acc**2, axis=1)))
    assert_allclose(j, res.metrics["tuned"]["objective"], rtol=1e-12)


def _peak_plus_rms(veh, ctrl, seeds) -> np.ndarray:
    """The short config's objective (peak + RMS body acceleration, 0.5 s) of ``ctrl`` on
    each of the white-noise roads ``seeds``, through the batched runner."""
    roads = [white_noise_road(s, 0.5, 1e-3, rms_m=5e-3) for s in seeds]
    plant = FullVehicle.for_params(veh, signal_set="body_acc")
    n = len(roads)
    keys = [jax.random.PRNGKey(0)] * n
    sig = run_batch(plant, [veh] * n, [ctrl] * n, roads, keys, None, 0.5, 400.0, 2000.0)
    acc = np.asarray(sig["body_acc"])
    return np.max(np.abs(acc), axis=1) + np.sqrt(np.mean(acc**2, axis=1))


def test_validation_seeds_score_the_optimum_and_the_grid_again(tuned, tmp_path):
    """``validation_seeds = 2`` from seed 21: the optimum, the start and the 2 x 2 grid
    scored on roads 21-22 equal the batched runner's exact objective on those roads
    (1e-12 relative); the tuning and the other metrics are those of the same config
    without validation, bit for bit; the report and gains.json name the seeds."""
    _, res0, gains0, _ = tuned
    path = write(tmp_path, extra="validation_seeds = 2\nvalidation_seed = 21")
    res = run_config(path, tmp_path / "out")
    folder = tmp_path / "out" / "tune"
    gains = json.loads((folder / "gains.json").read_text())
    grid = json.loads((folder / "grid.json").read_text())
    for k in res0.metrics:
        assert res.metrics[k] == res0.metrics[k]
    assert gains["values"] == gains0["values"]
    assert gains["roads"]["validation_seeds"] == [21, 22]
    assert "On 2 validation seed(s) (21-22" in res.report_md
    veh, _ = build_full_vehicle(*parse_config(path))
    ctx = BuildContext("full_vehicle", veh, str(path), "controllers[0]")
    base = {
        "name": "combined",
        "type": "mixed",
        "theta_threshold_deg": 0.1,
        "phi_threshold_deg": 0.1,
        "eq7": "principle",
        "i_min_a": 0.0,
        "i_max_a": 3.0,
    }
    tuned_j = _peak_plus_rms(veh, build_controller({**base, **gains["values"]}, ctx), (21, 22))
    assert_allclose(res.metrics["validation_tuned"]["objective"], tuned_j.mean(), rtol=1e-12)
    assert_allclose(gains["objective_validation_seeds_exact"], tuned_j.mean(), rtol=1e-12)
    start_j = _peak_plus_rms(veh, build_controller({**base, "rho": 0.6, "mu": 0.3}, ctx), (21, 22))
    assert_allclose(res.metrics["validation_start"]["objective"], start_j.mean(), rtol=1e-12)
    g = np.array(grid["objective_validation_seeds"])
    assert g.shape == (2, 2)
    for i, rho in enumerate(grid["rho"]):
        for j, mu in enumerate(grid["mu"]):
            ctrl = build_controller({**base, "rho": rho, "mu": mu}, ctx)
            assert_allclose(g[i, j], _peak_plus_rms(veh, ctrl, (21, 22)).mean(), rtol=1e-12)
    assert_allclose(
        res.metrics["validation_grid_best_validation_seeds"]["objective"], g.min(), rtol=1e-15
    )
    # the best grid point of the evaluation seeds, scored on the validation seeds
    e = np.array(grid["objective_eval_seeds"])
    k = np.unravel_index(np.argmin(e), e.shape)
    assert_allclose(res.metrics["validation_grid_best_eval_seeds"]["objective"], g[k], rtol=1e-15)


def test_from_gains_errors_name_the_file_and_key(tuned, tmp_path):
    path, _, gains, _ = tuned
    veh = SUV_DEFAULT.with_damper(SECTION22_LINEAR)
    ctx = BuildContext("full_vehicle", veh, str(path), "controllers[0]")
    base = {"name": "x", "type": "mixed"}
    with pytest.raises(ConfigError, match=r"controllers\[0\]\.from_gains' = 'nope.json': cannot"):
        apply_gains({**base, "from_gains": "nope.json"}, ctx)
    other = tmp_path / "g.json"
    other.write_text(json.dumps({**gains, "controller": "skyhook"}))
    with pytest.raises(ConfigError, match="tuned for controller type 'skyhook'"):
        apply_gains({**base, "from_gains": str(other)}, ctx)
    other.write_text(json.dumps({**gains, "values": {"gain": 1.0}}))
    with pytest.raises(ConfigError, match="sets 'gain', which type 'mixed' does not have"):
        apply_gains({**base, "from_gains": str(other)}, ctx)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"extra": "bounds = { rho = [0.8, 0.2] }"},
            r"'start'/'bounds': bounds for 'rho': lower 0.8 > upper 0.2",
        ),
        (
            {"extra": "bounds = { rho = [0.0, 0.5] }"},
            r"start value of 'rho' = 0.6 is not strictly inside its bounds \[0, 0.5\]",
        ),
        (
            {"extra": "bounds = { gain = [0.0, 0.5] }"},
            r"unknown parameter 'gain' of controller type 'mixed'; allowed: rho, mu",
        ),
        (
            {"extra": "bounds = { rho = [0.0, 2.0] }"},
            r"bounds for 'rho' = \[0, 2\] leave the parameter's range \[0, 1\]",
        ),
        (
            {"objective": "rms_pitch_deg = -1.0"},
            r"\[objective\]: objective weight of 'rms_pitch_deg' = -1.0; allowed: a finite",
        ),
        (
            {"objective": "rms_pitch_deg = nan"},
            r"key 'objective.rms_pitch_deg' = nan is out of range; allowed: number",
        ),
        (
            {"extra": "eval_seed = 2"},
            r"evaluation seeds \[2, 3\] overlap the tuning seeds \[1, 2\]",
        ),
        ({"extra": "tuning_seeds = 0"}, r"tuning_seeds' = 0"),
        (
            {"extra": "validation_seeds = 3\nvalidation_seed = 10"},
            r"keys 'validation_seed'/'validation_seeds': the validation seeds 10-12 overlap "
            r"the evaluation seeds \[11, 12\]",
        ),
        (
            {"extra": "validation_seeds = 2\nvalidation_seed = 0"},
            r"validation seeds 0-1 overlap the tuning seeds \[1, 2\]",
        ),
        ({"extra": "validation_seeds = -1"}, r"validation_seeds' = -1"),
        (
            {"extra": 'case = "tracks"\nvalidation_seeds = 2'},
            r"key 'validation_seeds' = 2 is read only in case 'appendix_d'",
        ),
        (
            {"optimiser": 'gradient = "forward"\ncheckpoint_every = 50'},
            r"key 'optimiser.checkpoint_every' = 50 applies to gradient = 'reverse' only",
        ),
        (
            {"optimiser": "checkpoint_every = -2"},
            r"key 'optimiser.checkpoint_every' = -2 is out of range",
        ),
        (
            {"table": 'from_gains = "g.json"'},
            r"controllers\[0\]\.from_gains' = 'g.json' is not read here: the grid sets rho",
        ),
    ],
)
def test_bad_tuning_input_names_the_file_and_key(tmp_path, kwargs, message):
    load_kinds()
    extra = kwargs.pop("extra", "")
    if "table" in kwargs:  # a key added to the [[controllers]] table
        p = tmp_path / "tune.toml"
        text = CONFIG.replace('type = "mixed"\n', f'type = "mixed"\n{kwargs.pop("table")}\n')
        p.write_text(text.format(extra="", objective="", optimiser=""))
    elif "eval_seed" in extra or "tuning_seeds" in extra:
        text = CONFIG.replace("eval_seed = 11\n", "") if "eval_seed" in extra else CONFIG
        text = text.replace("tuning_seeds = 2\n", "") if "tuning_seeds" in extra else text
        p = tmp_path / "tune.toml"
        p.write_text(text.format(extra=extra, objective="", optimiser=""))
    else:
        p = write(tmp_path, extra=extra, **kwargs)
    with pytest.raises(ConfigError, match=message) as exc:
        run_config(p, tmp_path / "out")
    assert str(p) in str(exc.value)


def test_tuning_space_sets_fields_in_si_units():
    """Config units in, SI fields out: a threshold in degrees lands in radians; the
    sigmoid transform round-trips."""
    space = TuningSpace.create(
        "mixed", {"mu": 0.25, "theta_threshold_deg": 0.5}, {"theta_threshold_deg": [0.0, 2.0]}
    )
    ctrl = space.apply(MixedController.for_vehicle(SUV_DEFAULT), np.array([0.25, 0.5]))
    assert_allclose(ctrl.mu, 0.25, rtol=0)
    assert_allclose(ctrl.theta_threshold, math.radians(0.5), rtol=1e-15)
    assert_allclose(space.from_u(space.to_u([0.25, 0.5])), [0.25, 0.5], rtol=1e-12)
    assert space.names == ("mu", "theta_threshold_deg")
    assert_allclose(space.upper, [1.0, 2.0], rtol=0)


def test_tuning_space_and_objective_refuse_bad_values():
    allowed = "add, clipped_lqr, fuzzy, groundhook, hybrid, mixed, qp_mpc, sh_add, skyhook"
    with pytest.raises(BoundsError, match=f"no tunable parameters; allowed: {allowed}"):
        TuningSpace.create("passive", {"current_a": 1.0})
    with pytest.raises(BoundsError, match="unknown parameter 'gain' of controller type 'fuzzy'"):
        TuningSpace.create("fuzzy", {"gain": 1.0})
    with pytest.raises(BoundsError, match=r"bounds for 'force_weight_per_n2' must be finite"):
        TuningSpace.create("clipped_lqr", {"force_weight_per_n2": 1e-6})  # no bounds given
    with pytest.raises(BoundsError, match="no parameter to tune"):
        TuningSpace.create("mixed", {})
    with pytest.raises(ParameterError, match="objective has no weights"):
        Objective({})
    with pytest.raises(ParameterError, match="every weight is 0"):
        Objective({"rms_body_acc": 0.0})
    with pytest.raises(ParameterError, match="the road set is empty"):
        ClosedLoopProblem.stack([])


class _Bowl:
    """A stand-in for :class:`ClosedLoopProblem` with the optimisers' interface: the
    loss ``(rho - 0.2)^2 + (mu - 0.8)^2`` per road, NaN once rho leaves 0.6 +/- 0.03
    (what a diverging closed loop hands back). It tests the optimisers' stop logic
    without compiling a closed loop."""

    def __init__(self, space):
        self.space, self.n_simulations = space, 0

    def value_and_grad_at(self, values, scale, roads):
        self.n_simulations += 2
        x = np.asarray(values, float)
        bad = abs(x[0] - 0.6) > 0.03
        loss = np.nan if bad else float((x[0] - 0.2) ** 2 + (x[1] - 0.8) ** 2)
        return loss, np.array([2 * (x[0] - 0.2), 2 * (x[1] - 0.8)]), np.zeros(2)

    def value_and_grad(self, u, scale, roads):
        x = np.asarray(self.space.from_u(jnp.asarray(u)))
        loss, g, se = self.value_and_grad_at(x, scale, roads)
        lo, hi = self.space.lower, self.space.upper
        return loss, g * (x - lo) * (hi - x) / (hi - lo), se


def test_a_diverging_run_stops_with_the_last_good_parameters():
    """Adam and L-BFGS-B stop at the first non-finite loss and return the last good
    values, saying so (Adam's first step at learning rate 0.2 moves rho by ~0.05)."""
    space = TuningSpace.create("mixed", {"rho": 0.6, "mu": 0.3})
    res = adam_tune(_Bowl(space), [0.6, 0.3], None, steps=4, learning_rate=0.2)
    assert res.diverged and res.message.startswith("non-finite loss at step 1")
    assert_allclose(res.values, [0.6, 0.3], rtol=1e-12)
    assert len(res.history) == 1 and res.n_simulations == 4
    res2 = lbfgsb_tune(_Bowl(space), [0.6, 0.3], None, scale=1.0)
    assert res2.diverged and res2.message.startswith("non-finite loss")
    assert abs(res2.values[0] - 0.6) <= 0.03 and len(res2.history) >= 1


def test_a_tuning_run_whose_loss_turns_nan_saves_the_last_good_parameters(tmp_path, monkeypatch):
    """The whole kind, with the closed loop's second gradient evaluation made NaN (the
    first is the real one, at the start point): the run completes, gains.json holds the
    start values (the last ones whose loss was finite) with ``diverged: true`` and the
    message, the reported objective is the exact law's at those values, and the report
    says that the run stopped."""
    load_kinds()
    original = ClosedLoopProblem.value_and_grad
    calls = []

    def nan_after_one(self, u, scale, roads):
        calls.append(scale)
        if len(calls) == 1:
            return original(self, u, scale, roads)
        return float("nan"), np.full(len(u), np.nan), np.zeros(len(u))

    monkeypatch.setattr(ClosedLoopProblem, "value_and_grad", nan_after_one)
    path = write(tmp_path)
    res = run_config(path, tmp_path / "out")
    gains = json.loads((tmp_path / "out" / "tune" / "gains.json").read_text())
    assert len(calls) == 2
    assert gains["optimiser"]["diverged"] is True
    assert gains["optimiser"]["message"].startswith("non-finite loss at step 1")
    assert gains["optimiser"]["n_simulations"] == 2  # the one good evaluation, two roads
    assert_allclose([gains["values"]["rho"], gains["values"]["mu"]], [0.6, 0.3], rtol=1e-12)
    assert "(**stopped: non-finite loss**)" in res.report_md
    assert math.isfinite(res.metrics["tuned"]["objective"])
    assert_allclose(
        res.metrics["tuned"]["objective"], res.metrics["start"]["objective"], rtol=1e-12
    )


def test_lbfgsb_reaches_a_bound_and_adam_descends():
    """On the bowl without the NaN region (bounds rho in [0, 0.5]): L-BFGS-B ends on the
    minimum (0.2, 0.8) to 1e-6; Adam lowers the loss."""

    class Clean(_Bowl):
        def value_and_grad_at(self, values, scale, roads):
            x = np.asarray(values, float)
            self.n_simulations += 2
            return float((x[0] - 0.2) ** 2 + (x[1] - 0.8) ** 2), 2 * (x - [0.2, 0.8]), np.zeros(2)

    space = TuningSpace.create("mixed", {"rho": 0.45, "mu": 0.3}, {"rho": [0.0, 0.5]})
    seen = []  # the progress callback: one call per gradient evaluation, in order
    res = lbfgsb_tune(
        Clean(space),
        [0.45, 0.3],
        None,
        scale=1.0,
        max_iter=50,
        callback=lambda k, x, loss: seen.append((k, loss)),
    )
    assert_allclose(res.values, [0.2, 0.8], atol=1e-6)
    assert seen == list(enumerate(res.history))
    seen.clear()
    res = adam_tune(
        Clean(space),
        [0.45, 0.3],
        None,
        steps=20,
        learning_rate=0.2,
        callback=lambda k, x, loss: seen.append((k, loss)),
    )
    assert res.history[-1] < 0.2 * res.history[0]
    assert seen == list(enumerate(res.history))


ISO_CONFIG = CONFIG.replace(
    'kind = "tuning"\n', 'kind = "tuning"\ncase = "iso8608"\nroad_class = "C"\nspeed_kmh = 40.0\n'
).replace("duration_s = 0.5", "duration_s = 1.0")


def test_iso8608_case_tunes_on_iso_roads(tmp_path):
    """Case 'iso8608': the roads are ISO 8608 class C at 40 km/h (workbench.tracks'
    iso8608 track under the four wheels, the rear axle a wheelbase behind), one per
    seed, equal bit for bit to roads built directly; the reported start objective (peak
    + RMS body acceleration) equals the exact mixed rule's own closed loops on the unseen
    roads (1e-12); gains.json names the road type, class and speed."""
    load_kinds()
    p = tmp_path / "iso.toml"
    p.write_text(ISO_CONFIG.format(extra="", objective="", optimiser='gradient = "forward"'))
    cfg, source = parse_config(p)
    setup = build_tuning(cfg, source)
    veh, _ = build_full_vehicle(cfg, source)
    wb = float(veh.wheelbase)
    track = make_track("iso8608", road_class="C", length_m=kmh_to_ms(40.0) * 1.0 + wb + 20.0)
    direct = [four_wheel_road(track, wb, 40.0, 1.0, 1e-3, seed=s) for s in (11, 12)]
    assert np.array_equal(np.asarray(setup.eval_roads.values), np.stack([r.values for r in direct]))
    assert float(np.std(direct[0].values)) > 1e-3  # a rough road, not the flat lead-in
    res = run_config(p, tmp_path / "out")
    gains = json.loads((tmp_path / "out" / "iso" / "gains.json").read_text())
    assert gains["roads"]["type"] == "iso8608"
    assert (gains["roads"]["road_class"], gains["roads"]["speed_kmh"]) == ("C", 40.0)
    plant = FullVehicle.for_params(veh, signal_set="full")
    ctrl = MixedController.for_vehicle(veh, rho=0.6, mu=0.3)
    ctrl = dataclasses.replace(
        ctrl, theta_threshold=math.radians(0.1), phi_threshold=math.radians(0.1)
    )
    j = []
    for r in direct:
        acc = np.asarray(closed_loop(plant, veh, ctrl, r, duration_s=1.0).signals["body_acc"])
        j.append(np.max(np.abs(acc)) + np.sqrt(np.mean(acc**2)))
    assert_allclose(res.metrics["start"]["objective"], np.mean(j), rtol=1e-12)
    assert "ISO 8608 class C at 40 km/h" in res.report_md


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (ISO_CONFIG.replace('road_class = "C"\n', ""), "key 'road_class' is required"),
        (
            ISO_CONFIG.replace("speed_kmh = 40.0\n", "speed_kmh = 40.0\nrms_mm = 3.0\n"),
            r"key 'rms_mm' = 3.0 is read only in case 'appendix_d'",
        ),
        (
            CONFIG.replace('kind = "tuning"\n', 'kind = "tuning"\nroad_class = "B"\n'),
            r"key 'road_class' = 'B' is read only in case 'iso8608'",
        ),
        (ISO_CONFIG.replace('road_class = "C"', 'road_class = "Z"'), "road_class"),
    ],
)
def test_iso8608_case_bad_road_keys_name_the_file_and_key(tmp_path, text, message):
    load_kinds()
    p = tmp_path / "iso.toml"
    p.write_text(text.format(extra="", objective="", optimiser=""))
    with pytest.raises(ConfigError, match=message) as exc:
        run_config(p, tmp_path / "out")
    assert str(p) in str(exc.value)
    assert not (tmp_path / "out" / "iso" / "gains.json").exists()
