"""Reference values printed in the seed paper, with their table numbers.

Keys follow the output contract (SI units). Controller names match the
experiment configs. Only what the paper prints is here; nothing derived.
"""

from __future__ import annotations

__all__ = ["REFERENCES", "TABLE3", "TABLE3_REDUCTION", "TABLE_C2"]

# Table 3, "RMS values of numerical results" (quarter car, B-level road, 20 km/h).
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
# Table 3's printed reduction ratios [%] (eq. 13).
TABLE3_REDUCTION = {"rms_body_acc": 11.78, "rms_suspension_travel": 7.69, "rms_tyre_load": -8.39}

# Table C2, "Detailed comparison values of control effectiveness" (same case as Table 3;
# note its passive RMS acceleration 0.5216 disagrees with Table 3's 0.4433).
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

REFERENCES = {"table3": TABLE3, "table_c2": TABLE_C2}
