"""Published reference numbers, each transcribed once: the seed paper and third parties.

The seed paper is "Full vehicle road testing of magnetorheological-based intelligent
suspension for sport utility vehicles" (``shared/seed/000_54d4dfa289885d27.txt``);
each constant names its table, equation or section. The last group holds numbers
published by others that serve as references or defaults (the Bouc-Wen benchmark,
Spencer et al. 1997); each names its publication.

Only transcribed numbers are here, in SI units (conversions noted), nothing fitted or
derived. Parameter objects built from them stay with their models
(``workbench.damper.TABLE1_PRINTED``, ``workbench.geometry.TABLE_B1``,
``workbench.quarter_car.SECTION41_PRINTED`` ...). Mappings introduced here are
read-only; those that results files serialise are plain dicts. Keys of the result
tables follow the output contract; controller names match the experiment configs.
This module imports nothing from the packages, so every layer may use it.
"""

from __future__ import annotations

from types import MappingProxyType
from typing import Any

__all__ = [
    "APPENDIX_A_FREQUENCIES_HZ",
    "BENCHMARK_PUBLISHED",
    "BOUCWEN_BENCHMARK_TRUE_SI",
    "CURRENT_LIMITS_A",
    "REFERENCES",
    "ROAD_TEST_TABLES",
    "SECTION22_DAMPING",
    "SECTION22_RIG",
    "SECTION34_MIXED_RULE",
    "SECTION41",
    "SECTION42_ROAD",
    "SECTION51_SENSORS",
    "SPENCER_1997_SI",
    "TABLE1",
    "TABLE2_MAPE",
    "TABLE3",
    "TABLE3_REDUCTION",
    "TABLE5_SPEEDS_KMH",
    "TABLE5_TARGET_MODES",
    "TABLE_B1_M",
    "TABLE_C2",
]

# -- section 2: the MR damper ---------------------------------------------------------

TABLE1 = MappingProxyType(
    {
        "c0": 2019.6,
        "c1": 329.5,
        "k0": 1876.1,
        "k1": 962.1,
        "alpha": 1327.9,
        "gamma": 950.9,
        "zeta": -175.7,
        "A": -1187.3,
    }
)
"""Table 1, "Key parameters of the hyperbolic tangent model", as printed.

The coefficients of the Bouc-Wen model eq. (1)-(3), keyed by the field names of
``workbench.damper.MRDamperParams``; the exponent ``n`` is not given.
"""

CURRENT_LIMITS_A = (0.0, 3.0)
"""Coil current range ``(I_min, I_max)`` [A]: section 2.2 (0.0-3.0 A DC) and section 3.4."""

SECTION22_DAMPING = MappingProxyType(
    {"passive": 1800.0, "mr_zero_field": 1200.0, "mr_max": 2700.0, "mr_max_current_a": 3.0}
)
"""Section 2.2 damping coefficients [N s/m].

``passive``: the vehicle's original passive damper; ``mr_zero_field`` and ``mr_max``:
the designed MR damper at zero field and at ``mr_max_current_a`` [A].
"""

SECTION22_RIG = MappingProxyType(
    {"amplitude_m": 0.03, "frequencies_hz": (4.0, 5.5), "currents_a": (0.0, 1.0, 2.0, 3.0)}
)
"""Section 2.2 test-rig protocol: 30.0 mm sinusoidal stroke at 4.0 and 5.5 Hz, DC
currents 0.0-3.0 A in 1.0 A steps (figures 4-6, Table 2)."""

TABLE2_MAPE: dict[tuple[float, float], tuple[float, float]] = {
    (0.0, 4.0): (0.1376, 0.1274),
    (1.0, 4.0): (0.4326, 0.3308),
    (2.0, 4.0): (0.1855, 0.2298),
    (3.0, 4.0): (0.2156, 0.1543),
    (0.0, 5.5): (0.0962, 0.1914),
    (1.0, 5.5): (0.0967, 0.3695),
    (2.0, 5.5): (0.1745, 0.3528),
    (3.0, 5.5): (0.1480, 0.3259),
}
"""Table 2, "MAPE values for modeling and experimental data of MR damper".

``(current [A], stroke frequency [Hz]) -> (force-displacement, force-velocity)`` MAPE,
eq. (2-1), for the 30 mm stroke. The paper prints them without a unit.
"""

# -- section 3.4 and Appendix D: the mixed rule ---------------------------------------

SECTION34_MIXED_RULE = MappingProxyType({"rho": 0.70, "mu": 0.10})
"""Mixed-rule parameters rho and mu of section 3.4, chosen in Appendix D (figure D1)."""

# -- section 4: the quarter car --------------------------------------------------------

SECTION41 = MappingProxyType({"m_s": 510.6, "m_u": 173.2, "k_s": 278e3, "k_t": 110e3})
"""Section 4.1 quarter car as printed: masses [kg], suspension and tyre stiffness [N/m]."""

SECTION42_ROAD = MappingProxyType({"road_class": "B", "speed_kmh": 20.0})
"""Section 4.2 road of the quarter-car study: ISO 8608 class and speed [km/h]."""

TABLE3 = {
    "passive": {
        "rms_body_acc": 0.4433,
        "rms_suspension_travel": 0.0039,
        "rms_tyre_load": 493.7,
    },
    "sky-hook": {
        "rms_body_acc": 0.3911,
        "rms_suspension_travel": 0.0036,
        "rms_tyre_load": 535.1,
    },
}
"""Table 3, "RMS values of numerical results" (quarter car, B-level road, 20 km/h)."""

TABLE3_REDUCTION = {"rms_body_acc": 11.78, "rms_suspension_travel": 7.69, "rms_tyre_load": -8.39}
"""Table 3's printed reduction ratios [%] (eq. 13)."""

# -- section 5: the full-vehicle road test ---------------------------------------------

SECTION51_SENSORS = MappingProxyType(
    {
        "rate_hz": 400.0,
        "lowpass_hz": 100.0,
        "accelerometer_range_g": 10.0,
        "accelerometer_sensitivity_v_per_g": 0.2,
        "accelerometer_bandwidth_hz": 1300.0,
        "adc_bits": 16,
    }
)
"""Section 5.1 instrumentation: sampling rate and low-pass cut-off [Hz]; capacitive
accelerometers of +/-10 g range, 200 mV/g (0.2 V/g) and 0-1300 Hz; 16-bit prototype
controller."""

TABLE5_SPEEDS_KMH = {
    "same_sine": 14.0,
    "opposite_sine": 10.0,
    "torture_pits": 10.0,
    "impact_bump": 7.0,
    "belgian_block": 7.0,
    "cobblestone": 7.0,
    "random_mix": 7.0,
}
"""Table 5: vehicle speed on each proving-ground track [km/h].

``random_mix`` is section 5.3.4's Belgian block and cobblestone combination; both
are driven at 7 km/h.
"""

TABLE5_TARGET_MODES = {
    "same_sine": ("vertical",),
    "opposite_sine": ("roll",),
    "torture_pits": ("vertical", "pitch"),
    "impact_bump": ("vertical", "pitch", "roll"),
    "belgian_block": ("vertical", "pitch", "roll"),
    "cobblestone": ("vertical", "pitch", "roll"),
    "random_mix": ("vertical", "pitch", "roll"),
}
"""Table 5: body modes each track targets (ticked columns)."""

_ROW_LABELS = {
    "rms_body_acc": "RMS body vertical acceleration (m/s^2)",
    "peak_body_acc": "Peak body vertical acceleration (m/s^2)",
    "rms_pitch_deg": "RMS pitch angle (deg)",
    "peak_pitch_deg": "Peak pitch angle (deg)",
    "rms_roll_deg": "RMS roll angle (deg)",
    "peak_roll_deg": "Peak roll angle (deg)",
}
# Table 6 prints its acceleration rows without "body".
_TABLE6_LABELS = {
    **_ROW_LABELS,
    "rms_body_acc": "RMS vertical acceleration (m/s^2)",
    "peak_body_acc": "Peak vertical acceleration (m/s^2)",
}


# Tables 6-10 as printed: passive, sky-hook, combined, then Gamma (eq. 13) of sky-hook
# and of the combined controller [%]; angles in degrees.
_TABLES_6_10 = """
table  track          metric          passive  skyhook  combined  gamma_sky  gamma_comb
6      same_sine      rms_body_acc    3.3075   1.6949   1.5261    48.96      53.86
6      same_sine      peak_body_acc   8.4968   4.3689   3.8288    49.58      53.94
7      opposite_sine  rms_roll_deg    3.0713   2.3008   2.0260    25.04      34.09
7      opposite_sine  peak_roll_deg   5.7373   3.9549   3.6705    31.07      36.02
8      torture_pits   rms_body_acc    0.8918   0.5576   0.4669    37.47      47.65
8      torture_pits   rms_pitch_deg   0.7826   0.4428   0.3849    43.42      50.82
8      torture_pits   rms_roll_deg    0.6591   0.4312   0.3997    34.58      39.36
8      torture_pits   peak_body_acc   4.6760   3.1542   2.5070    32.54      46.38
8      torture_pits   peak_pitch_deg  3.3583   2.5350   2.1280    24.52      36.63
8      torture_pits   peak_roll_deg   2.8935   1.8587   1.7169    36.80      40.66
9      impact_bump    rms_body_acc    1.7179   1.2855   1.1007    25.17      35.93
9      impact_bump    rms_pitch_deg   1.2484   1.0082   0.9213    19.24      26.20
9      impact_bump    peak_body_acc   6.8667   4.8167   3.9020    29.85      43.18
9      impact_bump    peak_pitch_deg  3.1782   2.7381   2.3354    13.85      26.52
10     random_mix     rms_body_acc    0.1847   0.1480   0.1326    19.87      28.21
10     random_mix     rms_pitch_deg   0.0932   0.0669   0.0544    28.22      41.63
10     random_mix     rms_roll_deg    0.1730   0.1033   0.0892    40.29      48.44
10     random_mix     peak_body_acc   0.8187   0.7288   0.5555    10.98      32.15
10     random_mix     peak_pitch_deg  0.4181   0.2724   0.2499    34.85      40.23
10     random_mix     peak_roll_deg   0.4922   0.3756   0.2806    23.69      42.99
"""


def _road_test_tables(text: str) -> dict[str, dict[str, Any]]:
    tables: dict[str, dict[str, Any]] = {}
    for line in text.strip().splitlines()[1:]:
        table, track, metric, *values = line.split()
        labels = _TABLE6_LABELS if table == "6" else _ROW_LABELS
        t = tables.setdefault(table, {"track": track, "rows": []})
        t["rows"].append((labels[metric], metric, *(float(v) for v in values)))
    return tables


ROAD_TEST_TABLES: dict[str, dict[str, Any]] = _road_test_tables(_TABLES_6_10)
"""Tables 6-10, the full-vehicle road tests (section 5.3), keyed by table number.

Each has the Table 5 track it was measured on and rows ``(label, metric, passive,
sky-hook, combined, Gamma_sky [%], Gamma_comb [%])`` with Gamma of eq. (13); angles
in degrees as printed.
"""

# -- appendices -----------------------------------------------------------------------

APPENDIX_A_FREQUENCIES_HZ = (1.15, 1.21, 1.39, 6.31, 6.32, 6.78, 6.79)
"""Appendix A (and Appendix D) modal frequencies of the 7-DOF vehicle [Hz]: heave,
pitch, roll, then the four wheel (twist and bending) modes."""

TABLE_B1_M = MappingProxyType(
    {
        "l_mn": 0.101,
        "l_oa": 0.104,
        "l_ap": 0.082,
        "a_y": 0.103,
        "a_z": 0.011,
        "b_y": 0.074,
        "b_z": 0.277,
        "c_y": 0.210,
        "c_z": 0.059,
        "m_y": 0.035,
        "m_z": 0.239,
        "n_y": 0.136,
        "n_z": 0.248,
        "p_y": 0.185,
        "p_z": 0.010,
        "d_cu": 0.135,
        "d_cly": 0.049,
        "d_clz": 0.025,
        "d_olz": 0.185,
        "d_oly": 0.010,
        "d_beta": 0.103,
    }
)
"""Table B1, "Geometrical parameters of quarter double-wishbone-type suspension" [m].

Keyed by the field names of ``workbench.geometry.DoubleWishboneGeometry``: arm
lengths, initial point coordinates (``a_y`` is A_y0 ...) and force arms.
"""

TABLE_C2 = {
    "passive": {
        "peak_body_acc": 1.7356,
        "peak_tyre_load": 1861.6,
        "rms_body_acc": 0.5216,
        "rms_tyre_load": 493.7,
    },
    "sky-hook": {
        "peak_body_acc": 1.4006,
        "peak_tyre_load": 1774.4,
        "rms_body_acc": 0.3911,
        "rms_tyre_load": 535.0,
    },
    "fuzzy": {
        "peak_body_acc": 1.5985,
        "peak_tyre_load": 1922.8,
        "rms_body_acc": 0.5243,
        "rms_tyre_load": 626.2,
    },
}
"""Table C2, "Detailed comparison values of control effectiveness by different controllers".

The same case as Table 3; its passive RMS acceleration 0.5216 disagrees with Table 3's
0.4433 (docs/seed-notes.md).
"""

REFERENCES = {"table3": TABLE3, "table_c2": TABLE_C2}
"""The quarter-car result tables by the name a config's ``reference`` key gives."""

# -- third-party references -------------------------------------------------------------

BENCHMARK_PUBLISHED = {
    "state-space ANN (Schoukens 2021)": 7.16e-6,
    "neural state-space (Forgione et al.)": 7.87e-6,
    "decoupled PNLSS (Esfahani et al. 2017)": 1.87e-5,
    "dynoNet": 4.52e-5,
    "NFIR": 1.63e-4,
}
"""Not the seed paper: published results on the Noel & Schoukens (2016) Bouc-Wen
benchmark, multisine test RMS simulation error [m], as listed in the benchmark data's
README (``shared/data``)."""

BOUCWEN_BENCHMARK_TRUE_SI = MappingProxyType(
    {
        "m": 2.0,
        "c": 10.0,
        "k": 5e4,
        "alpha": 5e4,
        "beta": 1e3,
        "gamma": 0.8,
        "delta": -1.1,
        "nu": 1.0,
    }
)
"""Not the seed paper: the true parameters of the Bouc-Wen benchmark system, Noel &
Schoukens (2016), section 2 (as in the data README), keyed by the fields of
``identification.models.BoucWenOscillatorParams``."""

SPENCER_1997_SI = MappingProxyType(
    {
        "c0a": 2100.0,
        "c0b": 350.0,
        "k0": 4690.0,
        "c1a": 28300.0,
        "c1b": 295.0,
        "k1": 500.0,
        "x0": 0.143,
        "alpha_a": 14000.0,
        "alpha_b": 69500.0,
        "gamma": 3.63e6,
        "beta": 3.63e6,
        "A": 301.0,
        "n": 2.0,
        "eta": 190.0,
    }
)
"""Not the seed paper: Spencer, Dyke, Sain & Carlson (1997), J. Eng. Mech. 123(3),
Table 1, modified Bouc-Wen MR damper, as quoted in ``shared/data/README.md`` (cm, N, V)
and converted to SI: N s/cm -> x100 N s/m, N/cm -> x100 N/m, cm -> x0.01 m,
cm^-2 -> x1e4 m^-2. Keyed by the fields of ``identification.models.SpencerParams``."""
