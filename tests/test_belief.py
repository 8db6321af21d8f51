"""The E state term (``warp_touch.belief``): its features against a NumPy reference written
from the definition, and its refresh schedule on a running env against estimates made directly
with ``warp_touch.pose.estimate``."""

import numpy as np
import pytest
import torch

from warp_touch.belief import WIDTH, Belief, features
from warp_touch.env import TouchEnv
from warp_touch.explorers import GridExplorer
from warp_touch.objects import load_object
from warp_touch.observations import observe
from warp_touch.pose import estimate
from warp_touch.rewards import FAST_POSE


def _quat_matrix(q):
    """Rotation matrix of a unit quaternion (x, y, z, w), from the textbook formula."""
    x, y, z, w = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _pose(axis, angle, t):
    axis = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    q = np.array([*(np.sin(angle / 2) * axis), np.cos(angle / 2)])
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = _quat_matrix(q), t
    return m


def _reference(ranked, samples, wrist):
    """The module docstring's definition, one sample and one hypothesis at a time."""
    best = ranked[0][0]
    posed_best = [best[:3, :3] @ s + best[:3, 3] for s in samples]
    centre = sum(posed_best) / len(samples)
    per_sample = []
    for i, s in enumerate(samples):
        num = sum(score * np.linalg.norm(pose[:3, :3] @ s + pose[:3, 3] - posed_best[i]) for pose, score in ranked[1:])
        per_sample.append(num / sum(score for _, score in ranked[1:]))
    spread = float(np.mean(per_sample))
    disputed = sum(d * p for d, p in zip(per_sample, posed_best)) / sum(per_sample)
    r_wrist = _quat_matrix(wrist[3:])
    return np.array([1.0, *(r_wrist.T @ (centre - wrist[:3])), spread, *(r_wrist.T @ (disputed - wrist[:3]))])


def test_features_match_a_numpy_reference():
    rng = np.random.default_rng(5)
    samples = rng.normal(size=(40, 3)) * 0.03
    ranked = [(_pose([1, 2, 0.5], 0.7, [0.10, -0.02, 0.30]), 0.6), (_pose([0, 0, 1], 1.9, [0.12, 0.0, 0.28]), 0.3),
              (_pose([1, 0, 0], -0.4, [0.09, -0.03, 0.31]), 0.1)]
    q = rng.normal(size=4)
    wrist = np.array([0.05, 0.2, 0.1, *(q / np.linalg.norm(q))])
    got = features(ranked, samples, wrist)
    assert got.shape == (WIDTH,) and got.dtype == np.float32
    np.testing.assert_allclose(got, _reference(ranked, samples, wrist), rtol=1e-5, atol=1e-7)


def test_features_of_agreeing_and_shifted_hypotheses():
    """One hypothesis: no spread, disputed at the centre. A second one shifted by d: the spread
    is |d| exactly and, every sample disputed alike, the disputed point is the centre."""
    samples = np.random.default_rng(2).uniform(-0.04, 0.04, size=(64, 3))
    best = _pose([0, 1, 0], 0.3, [0.0, 0.0, 0.25])
    wrist = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])  # the world frame
    alone = features([(best, 1.0)], samples, wrist)
    centre = (samples @ best[:3, :3].T + best[:3, 3]).mean(axis=0)
    np.testing.assert_allclose(alone, [1.0, *centre, 0.0, *centre], atol=1e-6)
    shifted = best.copy()
    shifted[:3, 3] += [0.003, -0.004, 0.0]
    two = features([(best, 0.9), (shifted, 0.1)], samples, wrist)
    np.testing.assert_allclose(two, [1.0, *centre, 0.005, *centre], atol=1e-6)


def test_the_belief_refreshes_every_n_steps_from_the_contacts_and_holds_in_between():
    obj = load_object("box")
    env = TouchEnv([obj], 2, seed=1)
    env.reset()
    belief = Belief(env, every=5, seed=0)
    grid = GridExplorer(env)
    seen = {}
    for step in range(1, 21):
        env.step(grid.act(), auto_reset=False)
        refreshed = belief.update()
        seen[step] = belief.features.clone()
        assert belief.update().size == 0  # once per step
        if step % 5:
            assert refreshed.size == 0
            torch.testing.assert_close(seen[step], seen.get(step - 1, torch.zeros(2, WIDTH)))
            continue
        np.testing.assert_array_equal(refreshed, [0, 1])
        wrist = env.state.wrist.numpy()
        for w in range(2):
            c = env.contacts(w)
            if len(c["points"]) < 8:
                assert not seen[step][w].any()
                continue
            est = estimate(c["points"], c["normals"], obj.vertices, obj.faces,
                           viewpoint_origin=env.state.wrist_start.numpy()[w, :3], seed=0, device=env.device,
                           config=FAST_POSE, contact_offset=env.config.contact_offset)
            np.testing.assert_allclose(seen[step][w].numpy(), features(est.ranked, belief.samples[0], wrist[w]), atol=1e-6)
    assert seen[20][:, 0].all()  # both worlds estimated by then
    assert observe(env, "BFTRME", belief).shape == (2, 46)
    torch.testing.assert_close(observe(env, "E", belief), belief.features)
    belief.forget(np.array([True, False]))
    assert not belief.features[0].any() and torch.equal(belief.features[1], seen[20][1])
    with pytest.raises(ValueError, match="needs a warp_touch.belief.Belief"):
        observe(env, "BFTRME")
    env.close()
