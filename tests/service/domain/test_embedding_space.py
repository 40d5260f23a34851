"""The embedding space's math at population scale, checked against the direct computation."""

import numpy as np

from service.domain.embedding_space import ServedSpace, Snapshot, nearest, pca_map


def _snapshot(phi: np.ndarray) -> Snapshot:
    ids = [f"p{i:06d}" for i in range(len(phi))]
    phi32 = phi.astype(np.float32)
    m = pca_map(ids, phi, 1)
    return Snapshot(ids, phi32, np.einsum("ij,ij->i", phi32, phi32), {u: i for i, u in enumerate(ids)}, m, b"")


def test_nearest_agrees_with_sorting_every_distance_ties_included():
    rng = np.random.default_rng(0)
    phi = rng.standard_normal((20_000, 32))
    phi[100:140] = phi[7] + 1e-4 * rng.standard_normal((40, 32))  # 40 near-copies of p000007
    phi[200] = phi[201] = phi[7] + 1.0  # an exact tie
    snap = _snapshot(phi)
    for who, k in ((7, 50), (200, 5), (3, 1), (19_999, 100)):
        d = np.linalg.norm(snap.phi.astype(np.float64) - snap.phi[who], axis=1)
        d[who] = np.inf
        want = np.argsort(d, kind="stable")[:k]
        got = nearest(snap, snap.user_ids[who], k)
        assert [u for u, _ in got] == [snap.user_ids[j] for j in want]
        np.testing.assert_allclose([x for _, x in got], d[want], rtol=1e-12)


def test_nearest_of_a_small_or_unknown_population():
    snap = _snapshot(np.eye(3))
    assert [u for u, _ in nearest(snap, "p000000", 10)] == ["p000001", "p000002"]
    assert nearest(snap, "nobody", 3) is None
    assert nearest(_snapshot(np.ones((1, 4))), "p000000", 3) == []


def test_the_map_is_the_principal_plane():
    rng = np.random.default_rng(1)
    phi = rng.standard_normal((5_000, 8)) * np.array([5.0, 3.0, 1, 1, 1, 1, 1, 1])
    m = pca_map([str(i) for i in range(len(phi))], phi, 1)
    centred = phi - phi.mean(0)
    _, s, vt = np.linalg.svd(centred, full_matrices=False)
    np.testing.assert_allclose(np.abs(m.xy), np.abs(centred @ vt[:2].T), atol=1e-8)
    np.testing.assert_allclose(m.explained_variance, (s**2 / (s**2).sum())[:2])
    assert m.explained_variance[0] > 0.5


def test_the_served_table_follows_puts_and_removals():
    rng = np.random.default_rng(2)
    space, want = ServedSpace(4), {}
    for step in range(3_000):
        user = f"u{rng.integers(200)}"
        if rng.random() < 0.3:
            space.remove(user)
            want.pop(user, None)
        else:
            want[user] = rng.standard_normal(4).astype(np.float32)
            space.put(user, want[user])
        if step % 500 == 0 or step == 2_999:
            ids, phi, index = space.copy()
            assert sorted(ids) == sorted(want) and len(phi) == len(ids)
            assert all(index[u] == i and np.array_equal(phi[i], want[u]) for i, u in enumerate(ids))
