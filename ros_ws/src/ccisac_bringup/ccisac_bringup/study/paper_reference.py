"""The paper's numbers that the reports print beside ours: their one home (docs/reference.md section 1).

Every constant names its source: a table or figure of the paper (Tables 1-3 are the source's labels
``tab.1``-``tab.3``, Sec. VI-A/B/C its results subsections ``sec.6.1``-``sec.6.3``; docs/reference.md
explains the numbering) or the authors' logged results. Levels are the codebook levels s = 2..6; method
names are the CLI names of ``ccisac_msgs_py.types.Method``. Only ``ccisac-eval`` (``recording``) and
``ccisac-paper`` (``paper``) read them; nothing here is a model parameter.

Table 1 is the exception: :data:`ccisac_bs.models.complexity.PAPER_TABLE1` stays beside the BS's own CLI
``ccisac-complexity``, which prints it and must not import ccisac_bringup (the dependency runs the other
way). It is re-exported here as ``PAPER_TABLE1``, imported on first use (it loads torch), so that this
module stays pure data.
"""

from __future__ import annotations

#: Table 2 (docs/reference.md section 1): V2EDA-guided beam steering, mean beams scanned per level s.
PAPER_STEERING = {2: 1.2908, 3: 1.4634, 4: 2.0048, 5: 3.4936, 6: 7.2173}
#: Table 2 / abstract / Sec. VI-C: mean reduction of the steering overhead over hierarchical scanning [%].
PAPER_STEERING_REDUCTION = 71.0
#: Fig. 10 as the text of Sec. VI-C quotes it (docs/reference.md section 1): level s -> (I1, top3 = I1..I3,
#: top4 = I1..I4, miss), None where not quoted.
PAPER_FIG10 = {2: (0.89, 1.0, 1.0, 0.0), 3: (0.84, None, 1.0, 0.0), 4: (None, None, 0.995, 0.005),
               5: (None, None, 0.995, 0.005), 6: (None, None, 0.924, 0.076)}

#: Table 3 by case (docs/reference.md section 1): method -> level s -> mean beams scanned while tracking
#: (KF's echo-loss rows are commented out in the paper's source).
PAPER_TABLE3 = {
    "snr0": {"echo-only": {2: 1.1308, 3: 1.1668, 4: 1.4478, 5: 1.9738, 6: 3.2682},
             "kf": {2: 1.2418, 3: 1.3325, 4: 1.6288, 5: 2.3809, 6: 4.7797},
             "mmfe": {2: 1.1003, 3: 1.1297, 4: 1.3680, 5: 1.8767, 6: 2.9875}},
    "snr-1": {"echo-only": {2: 1.1611, 3: 1.2032, 4: 1.4557, 5: 1.9814, 6: 3.4110},
              "kf": {2: 1.3266, 3: 1.4267, 4: 1.7496, 5: 2.6232, 6: 5.6807},
              "mmfe": {2: 1.1218, 3: 1.1556, 4: 1.3709, 5: 1.8909, 6: 3.1129}},
    "snr-2": {"echo-only": {2: 1.1890, 3: 1.2339, 4: 1.4821, 5: 2.0501, 6: 3.7365},
              "kf": {2: 1.3682, 3: 1.4904, 4: 1.8447, 5: 2.8739, 6: 6.1463},
              "mmfe": {2: 1.1312, 3: 1.1628, 4: 1.3739, 5: 1.9077, 6: 3.3198}},
    "few_lost": {"echo-only": {2: 1.1319, 3: 1.1722, 4: 1.4679, 5: 1.9882, 6: 3.3192},
                 "mmfe": {2: 1.1013, 3: 1.1330, 4: 1.3868, 5: 1.8901, 6: 3.0246}},
    "many_lost": {"echo-only": {2: 1.1336, 3: 1.1761, 4: 1.4590, 5: 2.0383, 6: 3.3848},
                  "mmfe": {2: 1.1144, 3: 1.1460, 4: 1.3914, 5: 1.9520, 6: 3.1761}},
}
#: The paper's KF has the authors' settings: its rows stand beside ``kf-authors`` too (ours tuned is ``kf``).
for _case in PAPER_TABLE3.values():
    if "kf" in _case:
        _case["kf-authors"] = _case["kf"]
#: Table 3 at transmit SNR 0 dB: what ``ccisac-eval`` compares a recording with.
PAPER_TRACKING = PAPER_TABLE3["snr0"]
#: Sec. VI-C / Table 3: MMFE's tracking-overhead reduction [%] over Echo-only and over KF, all cases (min, max).
PAPER_REDUCTION_VS_ECHO = (1.69, 11.15)
PAPER_REDUCTION_VS_KF = (11.39, 45.99)

#: Sec. VI-B: RMSE increase [deg] of the echo-loss cases over SNR 0: method -> ((few, many) azimuth,
#: (few, many) elevation).
PAPER_ECHO_LOSS_INCREASE = {"echo-only": ((0.01, 0.02), (0.03, 0.04)), "mmfe": ((0.00, 0.00), (0.01, 0.01))}
#: Vision-only's RMSE [deg] (az, el): the same in every case (it does not use the echo).
_VISION = (0.5051, 1.6321)
#: Angle RMSE [deg] (az, el) by case (authors' logged results, docs/reference.md section 1); None where not
#: given. The echo-loss rows are the SNR 0 values plus PAPER_ECHO_LOSS_INCREASE (the paper gives only the
#: increments); the offset cases are only bounded (PAPER_OFFSET_MAX_DEGRADATION).
PAPER_RMSE = {
    "snr0": {"mmfe": (0.3806, 0.7396), "echo-only": (0.5236, 0.7648), "kf": (0.8405, 0.9369),
             "mmfe-nofuse": (0.4459, None), "vision-only": _VISION},
    "snr-1": {"mmfe": (0.4210, 0.7360), "echo-only": (0.5823, 0.7711), "kf": (0.9943, 1.0568),
              "mmfe-nofuse": (0.5061, None), "vision-only": _VISION},
    "snr-2": {"mmfe": (0.4580, 0.7772), "echo-only": (0.6467, 0.8377), "kf": (1.0806, 1.1561),
              "mmfe-nofuse": (0.5683, None), "vision-only": _VISION},
    "few_lost": {"mmfe": (0.3806, 0.7496), "echo-only": (0.5336, 0.7948), "vision-only": _VISION},
    "many_lost": {"mmfe": (0.3806, 0.7496), "echo-only": (0.5436, 0.8048), "vision-only": _VISION},
}
for _case in PAPER_RMSE.values():
    if "kf" in _case:
        _case["kf-authors"] = _case["kf"]
del _case
#: The SNR 0 dB row of PAPER_RMSE: what ``ccisac-eval`` compares a recording with.
PAPER_RMSE_SNR0 = PAPER_RMSE["snr0"]
#: Sec. VI-B: largest RMSE increase [deg] (az, el) of the VSI/ESI offset cases over SNR 0.
PAPER_OFFSET_MAX_DEGRADATION = {"echo-only": (0.05, 0.03), "mmfe": (0.04, 0.03)}


def __getattr__(name: str):
    """``PAPER_TABLE1``: Table 1 (params, FLOPs, latency [ms] per model; docs/reference.md section 1), from
    :mod:`ccisac_bs.models.complexity`, imported on first use (module docstring)."""
    if name == "PAPER_TABLE1":
        from ccisac_bs.models.complexity import PAPER_TABLE1

        return PAPER_TABLE1
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["PAPER_STEERING", "PAPER_STEERING_REDUCTION", "PAPER_FIG10", "PAPER_TABLE3", "PAPER_TRACKING",
           "PAPER_REDUCTION_VS_ECHO", "PAPER_REDUCTION_VS_KF", "PAPER_ECHO_LOSS_INCREASE", "PAPER_RMSE",
           "PAPER_RMSE_SNR0", "PAPER_OFFSET_MAX_DEGRADATION", "PAPER_TABLE1"]  # noqa: F822 (PAPER_TABLE1: __getattr__)
