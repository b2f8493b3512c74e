"""The on-device dataset: paths are appended in order, a non-finite path is left out, and the
normalisation statistics are those of the stored transitions computed independently in numpy."""

import jax
import jax.numpy as jnp
import numpy as np

from gralb_jax import dataset as ds_lib
from gralb_jax.models.normalizer import masked_moments

T, O, A = 6, 3, 2


def _paths(key, n):
    k1, k2, k3 = jax.random.split(key, 3)
    return (jax.random.normal(k1, (n, T, O)), jax.random.uniform(k2, (n, T, A), minval=-1, maxval=1),
            jax.random.normal(k3, (n, T, O)))


def test_add_paths_leaves_out_non_finite_paths():
    obs, act, nxt = _paths(jax.random.PRNGKey(0), 4)
    nxt = nxt.at[1, 3, 0].set(jnp.nan)  # path 1 diverged at step 3
    act = act.at[2, 5, 1].set(jnp.inf)  # path 2 got an infinite action
    np.testing.assert_array_equal(ds_lib.finite_paths(obs, act, nxt), [True, False, False, True])
    ds = ds_lib.add_paths(ds_lib.Dataset.create(5, T, O, A), obs, act, nxt)
    assert int(ds.num_paths) == 2
    np.testing.assert_array_equal(ds.obs[:2], obs[jnp.array([0, 3])])
    np.testing.assert_array_equal(ds.next_obs[:2], nxt[jnp.array([0, 3])])
    assert np.all(np.isfinite(np.asarray(ds.obs))) and np.all(np.isfinite(np.asarray(ds.next_obs)))
    # The next batch goes after the kept paths and wraps around the capacity.
    obs2, act2, nxt2 = _paths(jax.random.PRNGKey(1), 4)
    ds = ds_lib.add_paths(ds, obs2, act2, nxt2)
    assert int(ds.num_paths) == 6
    np.testing.assert_array_equal(ds.obs[jnp.array([2, 3, 4, 0])], obs2)
    np.testing.assert_array_equal(ds.obs[1], obs[3])
    # A path whose physics the env flagged as diverged (finite: it was reset) is left out too.
    flag = jnp.zeros((4, T), bool).at[0, 2].set(True)
    np.testing.assert_array_equal(ds_lib.finite_paths(obs2, act2, nxt2, flag), [False, True, True, True])
    ds = ds_lib.add_paths(ds, obs2, act2, nxt2, flag)
    assert int(ds.num_paths) == 9
    np.testing.assert_array_equal(ds.obs[jnp.array([1, 2, 3])], obs2[1:])


def test_normalizer_of_the_stored_paths_only():
    obs, act, nxt = _paths(jax.random.PRNGKey(2), 3)
    bad_nxt = nxt.at[2, 0, 1].set(jnp.nan)
    ds = ds_lib.add_paths(ds_lib.Dataset.create(8, T, O, A), obs, act, bad_nxt)
    norm = ds_lib.fit(ds)
    o, a, d = (np.asarray(x[:2], np.float64).reshape(-1, x.shape[-1]) for x in (obs, act, nxt - obs))
    np.testing.assert_allclose(norm.obs_mean, o.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(norm.obs_std, o.std(0) + 1e-6, rtol=1e-5)
    np.testing.assert_allclose(norm.act_std, a.std(0) + 1e-6, rtol=1e-5)
    np.testing.assert_allclose(norm.delta_mean, d.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(norm.delta_std, d.std(0) + 1e-6, rtol=1e-5)


def test_masked_moments_ignore_whatever_masked_slots_hold():
    x = jnp.array([[1.0, 2.0], [3.0, jnp.nan], [jnp.inf, 5.0]])
    mean, std = masked_moments(x, jnp.array([1.0, 1.0, 0.0]))
    assert np.isnan(mean[1])  # a NaN that is not masked still shows
    mean, std = masked_moments(x[:, :1], jnp.array([1.0, 1.0, 0.0]))
    np.testing.assert_allclose(mean, [2.0])
    np.testing.assert_allclose(std, [1.0 + 1e-6])


def test_sampled_windows_come_from_stored_paths():
    obs, act, nxt = _paths(jax.random.PRNGKey(3), 3)
    ds = ds_lib.add_paths(ds_lib.Dataset.create(6, T, O, A), obs, act, nxt.at[0, 0, 0].set(jnp.nan))
    win = ds_lib.sample_windows(ds, jax.random.PRNGKey(4), 64, 3)
    assert win.obs.shape == (64, 3, O)
    starts = {tuple(np.asarray(w[0])) for w in win.obs}
    allowed = {tuple(np.asarray(obs[p, t])) for p in (1, 2) for t in range(T - 2)}
    assert starts <= allowed and len(starts) > 1
