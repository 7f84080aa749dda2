"""The limb fit of the 4D association (appliance.association.limb_fit)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from appliance.association import limb_fit
from appliance.skeletons import body25 as B

CHAINS = limb_fit.chains_array()
TEMPLATE = limb_fit.template_array()


def _fit(S, Mt, Et, wm, we, Lm, Le, sweeps=10):
    m, e = np.empty(3), np.empty(3)
    limb_fit.fit_chain(S, Mt, Et, wm, we, Lm, Le, sweeps, m, e)
    return m, e


def test_chain_fit_has_exact_lengths_and_is_optimal():
    rng = np.random.default_rng(0)
    for _ in range(20):
        S = rng.normal(size=3)
        Mt = S + rng.normal(size=3) * 0.3
        Et = Mt + rng.normal(size=3) * 0.3
        wm, we = rng.uniform(0.2, 1.0, 2)
        Lm, Le = rng.uniform(0.2, 0.4, 2)
        m, e = _fit(S, Mt, Et, wm, we, Lm, Le, sweeps=50)
        assert np.linalg.norm(m - S) == pytest.approx(Lm, abs=1e-9)
        assert np.linalg.norm(e - m) == pytest.approx(Le, abs=1e-9)
        cost = wm * np.sum((m - Mt) ** 2) + we * np.sum((e - Et) ** 2)

        # brute force over the two bone directions (spherical angles), from many starts
        def f(a):
            u = np.array([np.sin(a[0]) * np.cos(a[1]), np.sin(a[0]) * np.sin(a[1]), np.cos(a[0])])
            v = np.array([np.sin(a[2]) * np.cos(a[3]), np.sin(a[2]) * np.sin(a[3]), np.cos(a[2])])
            mm = S + Lm * u
            return wm * np.sum((mm - Mt) ** 2) + we * np.sum((mm + Le * v - Et) ** 2)
        best = min(minimize(f, rng.uniform(0, np.pi, 4), method="Nelder-Mead",
                            options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 4000}).fun for _ in range(8))
        assert cost <= best + 1e-6


def test_chain_fit_leaves_a_consistent_limb_alone():
    S = np.zeros(3)
    Mt = np.array([0.0, 0.0, -0.3])
    Et = np.array([0.2, 0.0, -0.3])
    m, e = _fit(S, Mt, Et, 1.0, 1.0, 0.3, 0.2)
    np.testing.assert_allclose(m, Mt, atol=1e-12)
    np.testing.assert_allclose(e, Et, atol=1e-12)


def _person(scale=1.1):
    """A BODY25 skeleton whose limbs have ``scale`` x template lengths, straight down."""
    X = np.full((25, 3), np.nan)
    for r, m, e in CHAINS:
        X[r] = [0.2 * r, 0.0, 1.4]
        X[m] = X[r] - [0, 0, scale * TEMPLATE[m]]
        X[e] = X[m] - [0, 0, scale * TEMPLATE[e]]
    bone = np.full((1, 25), np.nan)
    for r, m, e in CHAINS:
        bone[0, m] = np.linalg.norm(X[m] - X[r])
        bone[0, e] = np.linalg.norm(X[e] - X[m])
    return X, bone


def test_scale_is_the_median_ratio_of_running_to_template_bones():
    _, bone = _person(1.1)
    assert limb_fit.track_scale(bone[0], TEMPLATE, CHAINS, 4) == pytest.approx(1.1)
    bone[0, 4] = 10.0  # one wild bone does not move the median
    assert limb_fit.track_scale(bone[0], TEMPLATE, CHAINS, 4) == pytest.approx(1.1)
    few = np.full(25, np.nan)
    few[[3, 4, 6]] = 0.3
    assert np.isnan(limb_fit.track_scale(few, TEMPLATE, CHAINS, 4))


def test_fit_limbs_sets_scaled_template_lengths_for_tracked_people_only():
    X0, bone = _person(1.1)
    noisy = X0 + np.random.default_rng(1).normal(scale=0.03, size=X0.shape)
    X = np.stack([noisy, noisy])
    second = noisy.copy()
    second[7] = np.nan  # second person (untracked): no left wrist
    X[1] = second
    conf = np.ones((2, 25))
    ptrk = np.array([0, -1])
    alive = np.array([True, True])
    limb_fit.fit_limbs(X, conf, alive, ptrk, bone, TEMPLATE, CHAINS, 10, 4)
    for r, m, e in CHAINS:
        np.testing.assert_allclose(X[0, r], noisy[r])                       # roots stay
        assert np.linalg.norm(X[0, m] - X[0, r]) == pytest.approx(1.1 * TEMPLATE[m])
        assert np.linalg.norm(X[0, e] - X[0, m]) == pytest.approx(1.1 * TEMPLATE[e])
    np.testing.assert_array_equal(np.isnan(X[1]), np.isnan(second))
    np.testing.assert_allclose(X[1][np.isfinite(second)], second[np.isfinite(second)])  # untracked: unchanged

    # a chain without its end: the middle joint moves along its bone to the exact length
    X = second[None].copy()
    limb_fit.fit_limbs(X, conf[:1], alive[:1], np.array([0]), bone, TEMPLATE, CHAINS, 10, 4)
    assert np.isnan(X[0, 7]).all()
    d = X[0, 6] - X[0, 5]
    assert np.linalg.norm(d) == pytest.approx(1.1 * TEMPLATE[6])
    d0 = second[6] - second[5]
    np.testing.assert_allclose(d / np.linalg.norm(d), d0 / np.linalg.norm(d0))


def test_template_proportions_come_from_the_anny_default_body():
    """body25.TEMPLATE_LIMB_LENGTHS are anny's default body measured with the BODY25 regressor."""
    torch = pytest.importorskip("torch")
    from appliance.bodymodels.anny_model import DEFAULT_PHENOTYPE, load_anny_model
    from appliance.skeletons import smplx_layout

    model = load_anny_model()
    rest = model.rest(torch.tensor([DEFAULT_PHENOTYPE]))
    pts = rest.points()[0].numpy()
    j = smplx_layout.body25_regressor(model).apply(pts)
    for r, m, e in B.LIMB_CHAINS:
        assert np.linalg.norm(j[m] - j[r]) == pytest.approx(B.TEMPLATE_LIMB_LENGTHS[m], abs=2e-4)
        assert np.linalg.norm(j[e] - j[m]) == pytest.approx(B.TEMPLATE_LIMB_LENGTHS[e], abs=2e-4)
    height = float(pts[:, 2].max() - pts[:, 2].min())
    assert height == pytest.approx(B.TEMPLATE_HEIGHT_M, abs=2e-3)
    assert sum(x > 0 for x in B.TEMPLATE_LIMB_LENGTHS) == 8
