"""Semi-active control laws as pure ``init``/``step`` functions.

Every controller is an immutable module with ``init(plant, params) -> state`` and
``step(state, obs, ctx) -> (state, current_command)``; ``obs`` carries measured or
estimated signals (``v_s``, ``v_u``, ``a_s`` in SI units). Currents in A.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from workbench.paper import CURRENT_LIMITS_A
from workbench.validate import ParameterError, check_positive, check_range, is_concrete

__all__ = [
    "ADD",
    "FUZZY_TABLE_C1",
    "SHADD",
    "SMOOTH_LAWS",
    "SMOOTH_LAW_OF",
    "SWITCH_WIDTHS",
    "Controller",
    "FuzzyController",
    "Groundhook",
    "HybridSkyGround",
    "Passive",
    "SkyHook",
    "SmoothOnOff",
    "SmoothSkyHook",
    "skyhook_on",
    "smooth_surrogate",
]


class Controller(eqx.Module):
    """Interface of every controller, for both plants.

    ``init(plant, params) -> state`` and ``step(state, obs, ctx) -> (state, currents)``:
    ``obs`` is what the observer hands over (true or estimated signals, SI units),
    ``ctx`` a :class:`workbench.simulate.ControlContext` (time, road preview); the
    currents [A] are a scalar or one per damper. Per-corner laws read ``obs.v_s``,
    ``obs.v_u`` and ``obs.a_s``, which are scalars on the quarter car and (4,) arrays
    on the full vehicle, so the same law runs on both. ``preview_steps`` is the number
    of road samples ahead the controller wants in ``ctx.preview``; ``observation`` says
    whether it reads signals (every observer) or the plant state (``"state"``: fed by
    :class:`workbench.simulate.FullStateObserver`).
    """

    preview_steps: ClassVar[int] = 0
    # What the controller reads: "signals" (Plant.observe's named signals, true or
    # estimated) or "state" (the plant state and the road, workbench.simulate.StateObs).
    observation: ClassVar[str] = "signals"

    def init(self, plant: Any, params: Any) -> Any:
        return ()

    @abc.abstractmethod
    def step(self, state: Any, obs: Any, ctx: Any):
        """One control period: the new state and the current command(s) [A]."""


def _check_limits(owner: str, i_min: float, i_max: float) -> None:
    check_range(owner, "i_min", i_min, 0.0, 3.0)
    check_range(owner, "i_max", i_max, 0.0, 3.0)
    # Traced values (inside jit or grad) were checked when the object was first built.
    if is_concrete(i_min) and is_concrete(i_max) and float(i_min) > float(i_max):
        raise ParameterError(f"{owner}.i_min = {i_min} exceeds i_max = {i_max}")


class Passive(Controller):
    """Constant current (``current = 0`` is the paper's 'passive', Appendix C)."""

    current: float = 0.0

    def __check_init__(self) -> None:
        check_range("Passive", "current", self.current, 0.0, 3.0)

    def step(self, state, obs, ctx):
        return state, jnp.asarray(self.current, dtype=jnp.result_type(float))


def skyhook_on(v_s, v_rel):
    """Eq. (4) switching condition: ``v_s (v_s - v_u) >= 0``."""
    return v_s * v_rel >= 0.0


class SkyHook(Controller):
    """On/off sky-hook, eq. (4): ``I_max`` when ``v_s (v_s - v_u) >= 0`` else ``I_min``."""

    i_min: float = 0.0
    i_max: float = CURRENT_LIMITS_A[1]

    def __check_init__(self) -> None:
        _check_limits("SkyHook", self.i_min, self.i_max)

    def step(self, state, obs, ctx):
        on = skyhook_on(obs.v_s, obs.v_s - obs.v_u)
        return state, jnp.where(on, self.i_max, self.i_min)


class SmoothSkyHook(Controller):
    """Differentiable surrogate of eq. (4) for gradient-based tuning and calibration.

    ``I = I_min + (I_max - I_min) sigmoid(v_s (v_s - v_u) / width)``; tends to
    :class:`SkyHook` as ``width`` [m^2/s^2] -> 0. Results are always checked on
    the exact law.
    """

    width: float = 1e-4
    i_min: float = 0.0
    i_max: float = CURRENT_LIMITS_A[1]

    def __check_init__(self) -> None:
        check_positive("SmoothSkyHook", "width", self.width)
        _check_limits("SmoothSkyHook", self.i_min, self.i_max)

    def step(self, state, obs, ctx):
        s = obs.v_s * (obs.v_s - obs.v_u) / self.width
        return state, self.i_min + (self.i_max - self.i_min) * jax.nn.sigmoid(s)


class Groundhook(Controller):
    """On/off groundhook: ``I_max`` when ``-v_u (v_s - v_u) >= 0`` (damps wheel hop)."""

    i_min: float = 0.0
    i_max: float = CURRENT_LIMITS_A[1]

    def __check_init__(self) -> None:
        _check_limits("Groundhook", self.i_min, self.i_max)

    def step(self, state, obs, ctx):
        on = -obs.v_u * (obs.v_s - obs.v_u) >= 0.0
        return state, jnp.where(on, self.i_max, self.i_min)


class HybridSkyGround(Controller):
    """Hybrid sky/ground-hook: ``I = I_min + (I_max - I_min)(w s_sky + (1 - w) s_gnd)``.

    ``s_sky``, ``s_gnd`` are the on/off decisions of :class:`SkyHook` and
    :class:`Groundhook`; ``weight`` = 1 is pure sky-hook, 0 pure groundhook.
    """

    weight: float = 0.5
    i_min: float = 0.0
    i_max: float = CURRENT_LIMITS_A[1]

    def __check_init__(self) -> None:
        check_range("HybridSkyGround", "weight", self.weight, 0.0, 1.0)
        _check_limits("HybridSkyGround", self.i_min, self.i_max)

    def step(self, state, obs, ctx):
        v_rel = obs.v_s - obs.v_u
        sky = (obs.v_s * v_rel >= 0.0).astype(v_rel.dtype)
        gnd = (-obs.v_u * v_rel >= 0.0).astype(v_rel.dtype)
        frac = self.weight * sky + (1.0 - self.weight) * gnd
        return state, self.i_min + (self.i_max - self.i_min) * frac


class ADD(Controller):
    """Acceleration-driven damper (Savaresi et al. 2005): ``I_max`` when ``a_s (v_s - v_u) > 0``."""

    i_min: float = 0.0
    i_max: float = CURRENT_LIMITS_A[1]

    def __check_init__(self) -> None:
        _check_limits("ADD", self.i_min, self.i_max)

    def step(self, state, obs, ctx):
        on = obs.a_s * (obs.v_s - obs.v_u) > 0.0
        return state, jnp.where(on, self.i_max, self.i_min)


class SHADD(Controller):
    """Mixed sky-hook / ADD (Savaresi & Spelta 2007, J. Dyn. Syst. Meas. Control 129(4),
    eq. 7): ``I_max`` when ``a_s^2 <= alpha^2 v_s^2`` and ``v_s (v_s - v_u) > 0`` (sky-hook
    below the crossover) or ``a_s^2 > alpha^2 v_s^2`` and ``a_s (v_s - v_u) > 0`` (ADD
    above it), else ``I_min``. ``alpha_rad_s`` [rad/s] is the crossover frequency, the
    rule's one tuning parameter (the paper tunes it; the default, 2 pi x 2 Hz, lies
    between the body and wheel-hop modes of a passenger car)."""

    alpha_rad_s: float = 2.0 * np.pi * 2.0
    i_min: float = 0.0
    i_max: float = CURRENT_LIMITS_A[1]

    def __check_init__(self) -> None:
        check_positive("SHADD", "alpha_rad_s", self.alpha_rad_s)
        _check_limits("SHADD", self.i_min, self.i_max)

    def step(self, state, obs, ctx):
        v_rel = obs.v_s - obs.v_u
        low = obs.a_s**2 <= (self.alpha_rad_s * obs.v_s) ** 2
        on = jnp.where(low, obs.v_s * v_rel > 0.0, obs.a_s * v_rel > 0.0)
        return state, jnp.where(on, self.i_max, self.i_min)


# Unit widths (scale 1) of the on/off laws' sigmoid surrogates, each in the unit of the
# switching function it relaxes.
SWITCH_WIDTHS = {
    "sky_m2_per_s2": 1e-4,  # v_s (v_s - v_u), eq. (4)
    "ground_m2_per_s2": 1e-4,  # -v_u (v_s - v_u)
    "add_m2_per_s3": 1e-3,  # a_s (v_s - v_u)
    "crossover_m2_per_s4": 1e-2,  # alpha^2 v_s^2 - a_s^2 (SH-ADD's choice of law)
}


class SmoothOnOff(Controller):
    """Sigmoid surrogate of an on/off law, for gradient-based tuning.

    ``I = I_min + (I_max - I_min) d``. The degree ``d`` replaces each decision
    ``x >= 0`` of the exact law with ``sigmoid(x / width)``:

    - ``skyhook``: ``x = v_s (v_s - v_u)`` (eq. 4);
    - ``groundhook``: ``x = -v_u (v_s - v_u)``;
    - ``hybrid``: ``weight`` times sky-hook's degree plus ``1 - weight`` times
      groundhook's;
    - ``add``: ``x = a_s (v_s - v_u)``;
    - ``sh_add``: ADD's and sky-hook's degrees, mixed by the degree of
      ``alpha^2 v_s^2 - a_s^2 >= 0`` (sky-hook below the crossover).

    The widths are in the unit of their switching function (:data:`SWITCH_WIDTHS`). The
    surrogate tends to the exact law as the widths go to 0, away from the switching
    surfaces. Build it from an exact law with :func:`smooth_surrogate`. Results are
    always checked on the exact law.
    """

    law: str = eqx.field(static=True)
    weight: float = 0.5
    alpha_rad_s: float = 2.0 * np.pi * 2.0
    width_sky: float = SWITCH_WIDTHS["sky_m2_per_s2"]
    width_ground: float = SWITCH_WIDTHS["ground_m2_per_s2"]
    width_add: float = SWITCH_WIDTHS["add_m2_per_s3"]
    width_crossover: float = SWITCH_WIDTHS["crossover_m2_per_s4"]
    i_min: float = 0.0
    i_max: float = CURRENT_LIMITS_A[1]

    def __check_init__(self) -> None:
        if self.law not in SMOOTH_LAWS:
            raise ParameterError(
                f"SmoothOnOff.law = {self.law!r}; allowed: {', '.join(SMOOTH_LAWS)}"
            )
        check_range("SmoothOnOff", "weight", self.weight, 0.0, 1.0)
        for name in ("alpha_rad_s", "width_sky", "width_ground", "width_add", "width_crossover"):
            check_positive("SmoothOnOff", name, getattr(self, name))
        _check_limits("SmoothOnOff", self.i_min, self.i_max)

    def degree(self, obs):
        """The relaxed on-degree in [0, 1] (1: the exact law's ``I_max``)."""
        v_rel = obs.v_s - obs.v_u
        sky = jax.nn.sigmoid(obs.v_s * v_rel / self.width_sky)
        if self.law == "skyhook":
            return sky
        ground = jax.nn.sigmoid(-obs.v_u * v_rel / self.width_ground)
        if self.law == "groundhook":
            return ground
        if self.law == "hybrid":
            return self.weight * sky + (1.0 - self.weight) * ground
        add = jax.nn.sigmoid(obs.a_s * v_rel / self.width_add)
        if self.law == "add":
            return add
        low = jax.nn.sigmoid(
            ((self.alpha_rad_s * obs.v_s) ** 2 - obs.a_s**2) / self.width_crossover
        )
        return low * sky + (1.0 - low) * add

    def step(self, state, obs, ctx):
        return state, self.i_min + (self.i_max - self.i_min) * self.degree(obs)


def smooth_surrogate(controller: Controller, scale: Any = 1.0, **widths: float) -> SmoothOnOff:
    """The :class:`SmoothOnOff` surrogate of an exact on/off law (:class:`SkyHook`,
    :class:`Groundhook`, :class:`HybridSkyGround`, :class:`ADD`, :class:`SHADD`), with
    the same currents, weight and crossover, and every width :data:`SWITCH_WIDTHS` (or
    ``widths``, same keys) times ``scale``. Traceable in the exact law's fields and in
    ``scale``; hashable, so it can be a :class:`design.tuning.ClosedLoopProblem`'s
    ``smooth``.

    Raises
    ------
    ParameterError
        Another controller type, or an unknown width key.
    """
    unknown = sorted(set(widths) - set(SWITCH_WIDTHS))
    if unknown:
        raise ParameterError(
            f"smooth_surrogate: unknown widths {unknown}; allowed: {', '.join(SWITCH_WIDTHS)}"
        )
    law = SMOOTH_LAW_OF.get(type(controller))
    if law is None:
        raise ParameterError(
            f"smooth_surrogate: no surrogate for {type(controller).__name__}; allowed: "
            f"{', '.join(c.__name__ for c in SMOOTH_LAW_OF)}"
        )
    w = {k: widths.get(k, v) * scale for k, v in SWITCH_WIDTHS.items()}
    # the law's own settings (the hybrid weight, SH-ADD's crossover) where it has them
    own = {f: getattr(controller, f) for f in ("weight", "alpha_rad_s") if hasattr(controller, f)}
    return SmoothOnOff(
        law,
        **own,
        width_sky=w["sky_m2_per_s2"],
        width_ground=w["ground_m2_per_s2"],
        width_add=w["add_m2_per_s3"],
        width_crossover=w["crossover_m2_per_s4"],
        i_min=controller.i_min,
        i_max=controller.i_max,
    )


# The exact on/off laws and the SmoothOnOff law of each (smooth_surrogate).
SMOOTH_LAW_OF: dict[type, str] = {
    SkyHook: "skyhook",
    Groundhook: "groundhook",
    HybridSkyGround: "hybrid",
    ADD: "add",
    SHADD: "sh_add",
}
SMOOTH_LAWS = tuple(SMOOTH_LAW_OF.values())


# Table C1: rows are dz_s/dt, columns dz_s/dt - dz_u/dt, both in the order
# NB, NS, Z, PS, PB (the printed header lists PB before PS; the rows are
# symmetric in PS/PB, so the table is the same either way). Output labels
# S (small), M (medium), H (high).
FUZZY_LABELS = ("NB", "NS", "Z", "PS", "PB")
FUZZY_TABLE_C1 = (
    ("H", "H", "M", "S", "S"),
    ("H", "H", "M", "S", "S"),
    ("M", "M", "M", "M", "M"),
    ("S", "S", "M", "H", "H"),
    ("S", "S", "M", "H", "H"),
)
_OUTPUT_LEVEL = {"S": 0.0, "M": 0.5, "H": 1.0}


def _tri_memberships(u):
    """Five triangular memberships on ``[-1, 1]`` with peaks at -1, -0.5, 0, 0.5, 1.

    Inputs are saturated at +/-1, so the outer sets act as shoulders; memberships
    sum to one everywhere.
    """
    u = jnp.clip(u, -1.0, 1.0)
    centres = jnp.array([-1.0, -0.5, 0.0, 0.5, 1.0])
    return jnp.clip(1.0 - jnp.abs(u - centres) / 0.5, 0.0, 1.0)


class FuzzyController(Controller):
    """Fuzzy controller of Table C1.

    Inputs ``v_s / v_s_scale`` and ``(v_s - v_u) / v_rel_scale`` (scales in m/s,
    config values), five triangular sets each (:func:`_tri_memberships`),
    product inference and weighted-average defuzzification of the singletons
    S = 0, M = 0.5, H = 1 (times ``I_max - I_min``, plus ``I_min``).
    """

    v_s_scale: float = 0.1
    v_rel_scale: float = 0.2
    i_min: float = 0.0
    i_max: float = CURRENT_LIMITS_A[1]

    def __check_init__(self) -> None:
        check_positive("FuzzyController", "v_s_scale", self.v_s_scale)
        check_positive("FuzzyController", "v_rel_scale", self.v_rel_scale)
        _check_limits("FuzzyController", self.i_min, self.i_max)

    @staticmethod
    def rule_matrix() -> np.ndarray:
        """Table C1 as output levels, rows dz_s, columns dz_s - dz_u (NB..PB)."""
        return np.array([[_OUTPUT_LEVEL[c] for c in row] for row in FUZZY_TABLE_C1])

    def step(self, state, obs, ctx):
        mu_s = _tri_memberships(obs.v_s / self.v_s_scale)
        mu_r = _tri_memberships((obs.v_s - obs.v_u) / self.v_rel_scale)
        w = mu_s[:, None] * mu_r[None, :]
        level = jnp.sum(w * jnp.asarray(self.rule_matrix())) / jnp.sum(w)
        return state, self.i_min + (self.i_max - self.i_min) * level
