"""Warning lead time and false alarms (pipeline/evaluation/contact_eval.py) on hand-made traces with known
answers, and on a short simulated run of the whole pipeline."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from pipeline.distance.contact import ContactConfig
from pipeline.evaluation.contact_eval import (
    ContactSample,
    evaluate_rules,
    format_table,
    score_trace,
    true_contacts,
)
from pipeline.types import InstrumentDistance

FPS = 30.0


def _t(seconds: float) -> np.ndarray:
    return np.arange(int(round(seconds * FPS))) / FPS


class TestScoreTrace:
    def test_lead_time_and_false_alarm_known_answers(self):
        t = _t(10.0)
        d = np.full(t.size, 0.02)
        d[(t >= 2.0) & (t < 3.5)] = 0.003          # one true contact: 1.5 s under 5 mm, onset at 2.0 s
        warn = ((t >= 1.5) & (t < 3.6)) | ((t >= 6.0) & (t < 6.2))  # 500 ms ahead, and one at 2 cm
        s = score_trace(t, d, warn)
        assert s.contacts == 1 and s.missed == 0
        assert s.lead_ms == [pytest.approx(500.0)]
        assert s.false_alarms == 1
        assert s.minutes == pytest.approx(t[-1] / 60) and s.false_alarms_per_min == pytest.approx(60 / t[-1])

    def test_contact_without_warning_at_onset_is_missed(self):
        t = _t(5.0)
        d = np.where((t >= 1.0) & (t < 2.5), 0.002, 0.02)
        s = score_trace(t, d, (t >= 1.2) & (t < 2.5))  # came on 200 ms late
        assert (s.contacts, s.missed, s.lead_ms, s.false_alarms) == (1, 1, [], 0)
        assert s.late_ms == [pytest.approx(200.0)]
        # a warning that comes on only after the contact ended is not "late" for it
        assert score_trace(t, d, (t >= 3.0) & (t < 3.2)).late_ms == []

    def test_n_c_rule_one_second_and_brief_touches(self):
        t = _t(6.0)
        d = np.full(t.size, 0.02)
        d[30:59] = 0.004   # 29 frames = 0.967 s: not an N_c contact
        d[90:120] = 0.004  # 30 frames = 1.0 s: one
        assert true_contacts(t, d) == [90]
        warn = np.zeros(t.size, bool)
        warn[25:60] = True  # a warning around the brief touch is not a false alarm: it did touch
        s = score_trace(t, d, warn)
        assert s.false_alarms == 0 and s.contacts == 1 and s.missed == 1
        assert score_trace(t, d, warn, min_duration_s=0.0).lead_ms == [pytest.approx(5 / FPS * 1e3)]

    def test_unknown_truth_breaks_a_contact(self):
        t = _t(4.0)
        d = np.where((t >= 1.0) & (t < 2.5), 0.002, 0.02)
        d[50] = np.nan
        assert true_contacts(t, d) == []


def _samples(t, truth, measured, fresh=None):
    fresh = np.ones(t.size, bool) if fresh is None else fresh
    far = InstrumentDistance(distance_m=0.05)
    return [ContactSample(float(ti), bool(fi), InstrumentDistance(distance_m=float(mi)), far, float(di), 0.05)
            for ti, di, mi, fi in zip(t, truth, measured, fresh)]


def test_ttc_rule_warns_earlier_than_distance_only_on_a_fast_approach():
    """Approach at 3 cm/s to 2 mm, dwell 2 s, retreat; measured = truth + 0.5 mm jitter. Distance only warns
    when d < 5 mm (~100 ms ahead at best); the TTC rule from the warn zone's edge (1 cm) on."""
    rng = np.random.default_rng(0)
    t = _t(8.0)
    truth = np.clip(0.05 - 0.03 * t, 0.002, None)
    truth[t > 4.5] = np.minimum(0.002 + 0.03 * (t[t > 4.5] - 4.5), 0.05)
    measured = truth + rng.normal(0, 0.0005, t.size)
    cfg = ContactConfig()
    scores = {s.rule: s for s in evaluate_rules(_samples(t, truth, measured), cfg)}
    ttc, dist = scores["TTC + distance"], scores["distance only"]
    assert ttc.contacts == dist.contacts == 1
    # (> 300 ms before the warn zone; with the TTC rule only under 1 cm: 5 mm at 3 cm/s = 167 ms ahead)
    assert ttc.missed == 0 and ttc.lead_ms[0] > 150
    assert dist.missed == 1 or dist.lead_ms[0] < 150
    assert ttc.false_alarms == 0
    table = format_table(list(scores.values()), title="t")
    assert "TTC + distance" in table and "distance only" in table


def test_no_data_never_counts_as_warned():
    t = _t(4.0)
    truth = np.where((t >= 1.0) & (t < 3.0), 0.002, 0.03)
    fresh = ~((t >= 0.5) & (t < 1.5))  # stale across the onset
    scores = {s.rule: s for s in evaluate_rules(_samples(t, truth, truth, fresh), ContactConfig())}
    assert all(s.missed == s.contacts == 1 for s in scores.values())


SHARED = Path(__file__).resolve().parents[2] / ".." / "shared"


def test_short_simulated_run_warns_before_a_close_pass(cfg):
    """40 frames of the whole pipeline around the simulator's first PSM1 close pass under 5 mm (frame ~3520):
    every FrameResult carries both instruments' contact states, and the TTC rule is on at the pass."""
    from pipeline.evaluation.contact_eval import run_sim_contact_eval

    samples, start = run_sim_contact_eval(cfg, frames=40, start_frame=3495, progress=False)
    assert start == 3495 and len(samples) == 40
    t = np.array([s.stamp_s for s in samples])
    truth = np.array([s.true_psm1_m for s in samples])
    assert (truth < 0.005).any(), "the simulated task changed: no close pass in this window"
    measured = np.array([s.psm1.distance_m for s in samples])
    assert np.isfinite(measured).mean() > 0.9
    # registration + capsule distance track the truth within a few mm here
    assert np.nanmedian(np.abs(measured - truth)) < 0.003
    scores = {s.rule: s for s in evaluate_rules(samples, cfg.contact, min_duration_s=0.0)}
    assert scores["TTC + distance"].missed == 0
    assert scores["TTC + distance"].contacts >= 1
    ttc_lead = scores["TTC + distance"].lead_ms[0]
    dist = scores["distance only"]
    assert dist.missed == dist.contacts or ttc_lead >= dist.lead_ms[0]
    assert not math.isnan(ttc_lead)


def _min_jerk(a: float, b: float, n: int) -> np.ndarray:
    tau = np.linspace(0.0, 1.0, n)
    return a + (b - a) * (10 * tau**3 - 15 * tau**4 + 6 * tau**5)


def _dwell_episodes() -> tuple[np.ndarray, np.ndarray]:
    """(t, true d): the dwell scenario's two episode kinds, as distances: a near miss (19.5 -> 7.5 mm in 0.8 s,
    minimum jerk, 28 mm/s peak, 1.1 s there, back) and a true contact (15 -> 3 mm in 0.8 s, 1.5 s there,
    back), each from a 0.5 s rest, twice."""
    parts = []
    for a, b, dwell in ((0.0195, 0.0075, 1.1), (0.015, 0.003, 1.5)) * 2:
        parts += [np.full(15, a), _min_jerk(a, b, 24), np.full(int(dwell * FPS), b), _min_jerk(b, a, 24)]
    d = np.concatenate(parts)
    return np.arange(d.size) / FPS, d


def test_near_misses_warn_half_as_often_and_contacts_keep_their_lead():
    """Ten seeds of measured = truth + 0.6 mm bias + 0.22 mm jitter (the pipeline's error on the dwell scenario),
    20 near misses and 20 contacts. Without noise neither TTC rule warns on these near misses (the constant-
    velocity TTC stays above 0.4 s); with it, the filtered closing speed's error does. Measured: the previous
    rule warns on all 20, today's on 11 (confirmation on 2 frames), and today's still warns before every
    contact by >= 133 ms (median 167), where the distance-only rule is a frame ahead at best."""
    from pipeline.evaluation.contact_eval import PREVIOUS_RULE  # noqa: F401 (the rule --previous scores)

    t, truth = _dwell_episodes()
    fa = {"TTC + distance": 0, "TTC, previous rule": 0}
    leads, dist_leads, dist_missed, contacts = [], [], 0, 0
    for seed in range(10):
        rng = np.random.default_rng(seed)
        measured = truth + 0.0006 + rng.normal(0, 0.00022, t.size)
        scores = {s.rule: s for s in evaluate_rules(_samples(t, truth, measured), ContactConfig(), previous=True)}
        for k in fa:
            fa[k] += scores[k].false_alarms
        new = scores["TTC + distance"]
        assert new.contacts == 2 and new.missed == 0
        leads += new.lead_ms
        dist_missed += scores["distance only"].missed
        dist_leads += scores["distance only"].lead_ms
        contacts += new.contacts
    assert fa["TTC, previous rule"] >= 18, fa
    assert fa["TTC + distance"] <= 0.6 * fa["TTC, previous rule"], fa
    assert min(leads) >= 130 and np.median(leads) >= 160
    # the distance-only rule: late on about half, at most a frame ahead on the rest
    assert contacts == 20 and dist_missed >= 5 and max(dist_leads) <= 34


def test_cli_previous_scores_both_rules_on_the_same_frames(capsys):
    """`safear sim contact-eval --on-truth --previous --json`: the previous rule's row comes with the final
    one, scored on the same frames (the dwell scenario's first 3 s: PSM1's first contact)."""
    import json

    from server.cli import main

    assert main(["sim", "contact-eval", "--scenario", "dwell", "--on-truth", "--frames", "90", "--start-frame", "0",
                 "--previous", "--json", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = {r["rule"]: r for r in next(iter(out["tables"].values()))}
    assert set(rows) == {"distance only", "distance + hysteresis", "TTC + distance", "TTC, previous rule"}
    for rule in ("TTC + distance", "TTC, previous rule"):
        assert rows[rule]["contacts"] == 1 and rows[rule]["missed"] == 0 and rows[rule]["lead_ms"][0] >= 130
