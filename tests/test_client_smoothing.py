"""Client-side One Euro smoothing of the smplx stream: less jitter on a still person at no
bias, no flip of a rotation near a half turn, a gap or another epoch starts afresh; the jitter
measure of `eval sim` (acceleration error) is 0 for an exact motion and grows with noise."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from _stream_people import stream_people
from appliance.client.smoothing import OneEuroSettings, StreamSmoother
from appliance.evaluation.fitting import FittedPerson, accel_error
from appliance.fitting.layout import make_layout

PERIOD_NS = 33_333_333   # 30 Hz


def _body(t: int, people: list[dict], epoch: int = 1) -> dict:
    return {"frame": t, "timestamp_ns": t * PERIOD_NS, "epoch": epoch, "people": people}


def _accel(x: np.ndarray) -> float:
    return float(np.abs(x[2:] - 2 * x[1:-1] + x[:-2]).mean())


def test_a_still_noisy_person_is_steadied_without_bias():
    rng = np.random.default_rng(0)
    base = stream_people(make_layout(52), frames=1, track_id=2)[0]
    sm = StreamSmoother(OneEuroSettings(min_cutoff_hz=3.0, beta=0.0))
    raw, out = [], []
    for t in range(90):
        p = dict(base)
        p["transl"] = (base["transl"] + rng.normal(0, 0.005, 3)).astype(np.float32)
        p["body_pose"] = (base["body_pose"] + rng.normal(0, 0.02, (21, 3))).astype(np.float32)
        raw.append(p)
        out.append(sm.smooth(_body(t, [p]))["people"][0])
    for name in ("transl", "body_pose"):
        r = np.array([p[name] for p in raw], np.float64)[30:]
        s = np.array([p[name] for p in out], np.float64)[30:]
        assert _accel(s) < _accel(r) / 3, name                        # far less jitter
        assert np.abs(s.mean(0) - np.asarray(base[name], np.float64)).max() < 0.01, name   # no bias
        assert s.dtype == np.float64 and out[-1][name].dtype == np.float32
    assert np.array_equal(out[-1]["shape"], base["shape"])              # passed through


def test_a_rotation_near_a_half_turn_does_not_flip():
    """pi - 0.01 about x and about -x are nearly the same rotation: the output stays a near half
    turn about x (a component-wise average of the two axis-angle vectors would be ~0)."""
    sm = StreamSmoother(OneEuroSettings(min_cutoff_hz=1.0, beta=0.0))
    base = stream_people(make_layout(52), frames=1, track_id=0)[0]
    for t in range(20):
        angle = np.pi - 0.01
        p = dict(base, global_orient=np.array([angle if t % 2 else -angle, 0.0, 0.0], np.float32))
        got = sm.smooth(_body(t, [p]))["people"][0]["global_orient"]
        want = Rotation.from_rotvec([np.pi, 0.0, 0.0])
        assert (Rotation.from_rotvec(got.astype(np.float64)) * want.inv()).magnitude() < 0.02, (t, got)


def test_a_gap_or_another_epoch_starts_afresh():
    base = stream_people(make_layout(52), frames=1, track_id=5)[0]
    moved = dict(base, transl=(base["transl"] + np.float32(1.0)).astype(np.float32))
    sm = StreamSmoother(OneEuroSettings(min_cutoff_hz=1.0, beta=0.0, max_gap_s=0.5))
    sm.smooth(_body(0, [base]))
    lagging = sm.smooth(_body(1, [moved]))["people"][0]["transl"]
    assert np.abs(lagging - moved["transl"]).max() > 0.5                 # smoothed: lags the jump
    sm2 = StreamSmoother(OneEuroSettings(min_cutoff_hz=1.0, beta=0.0, max_gap_s=0.5))
    sm2.smooth(_body(0, [base]))
    after_gap = sm2.smooth(_body(30, [moved]))["people"][0]["transl"]    # 1 s later
    assert np.array_equal(after_gap, moved["transl"])
    sm3 = StreamSmoother(OneEuroSettings(min_cutoff_hz=1.0, beta=0.0))
    sm3.smooth(_body(0, [base], epoch=1))
    other = sm3.smooth(_body(1, [moved], epoch=2))["people"][0]["transl"]  # the ids started again
    assert np.array_equal(other, moved["transl"])


def test_accel_error_is_zero_for_an_exact_motion_and_grows_with_noise():
    T = 12
    t = np.arange(T, dtype=np.float64)[:, None, None]
    body = np.zeros((T, 1, 25, 3)) + 0.01 * t[:, None] ** 2 + np.linspace(0, 1, 25)[None, None, :, None]
    gt = {"joints_body25": body, "face68": np.zeros((T, 1, 68, 3)), "hands": np.zeros((T, 1, 2, 21, 3)),
          "present": np.ones((T, 1), bool)}

    def fits(noise):
        rng = np.random.default_rng(1)
        return {k: [FittedPerson(0, body[k, 0] + 0.002 + rng.normal(0, noise, (25, 3)), np.zeros((2, 21, 3)),
                                 np.zeros((68, 3)))] for k in range(T)}

    exact, noisy = accel_error(fits(0.0), gt), accel_error(fits(0.003), gt)
    assert exact["frame_triples"] == T - 2
    assert exact["accel_error_mm"]["body"] < 1e-9 and abs(exact["accel_true_mm"]["body"] - 20.0 * 3 ** 0.5) < 1e-6
    assert 5.0 < noisy["accel_error_mm"]["body"] < 20.0


def test_a_smoothed_take_has_no_lag_and_less_noise():
    """A person walking at 1 m/s with 5 mm of noise, 30 Hz: the live filter lags the walk, the
    take smoothing (forward and backward) does not, and both take most of the noise away."""
    from appliance.client.smoothing import PersonSmoother, smooth_take

    rng = np.random.default_rng(2)
    base = stream_people(make_layout(52), frames=1, track_id=1)[0]
    T = 90
    true = np.array([[t / 30.0, 0.0, 1.0] for t in range(T)])
    records = [dict(base, transl=(true[t] + rng.normal(0, 0.005, 3)).astype(np.float32), joints=np.zeros((55, 3)))
               for t in range(T)]
    records[40] = None                                               # a frame without the person
    stamps = [t * PERIOD_NS for t in range(T)]
    take = smooth_take(records, stamps, 10.0)
    live = PersonSmoother(OneEuroSettings(min_cutoff_hz=10.0, beta=0.0))
    live_x = np.array([live.smooth(r, s)["transl"] if r is not None else true[i]
                       for i, (r, s) in enumerate(zip(records, stamps))], np.float64)
    mid = [t for t in range(10, T - 10) if t != 40]
    take_x = np.array([take[t]["transl"] for t in mid], np.float64)
    raw_x = np.array([records[t]["transl"] for t in mid], np.float64)
    lag = lambda x: float(np.mean(true[mid, 0] - x[:, 0]))           # noqa: E731 - metres behind the walk
    assert take[40] is None and "joints" not in take[0]              # stale posed joints dropped
    assert abs(lag(take_x)) < 0.002 and lag(live_x[mid]) > 0.01      # no lag / a live filter's lag
    assert _accel(take_x) < _accel(raw_x) / 2.5
