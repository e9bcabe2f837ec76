"""UPM invariants: the growth rule, the neuron cap, determinism, the validity audit, the schedule, the graph."""
from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from iik_core.model import train_model
from iik_core.model_file import encode_model
from iik_core.posture import PostureSpace
from iik_core.posture_map import UPMParams, audit, train_upm

SINGLE_PASS = dict(learning_rate=0.5, learning_rate_step=0.5)  # schedule: one pass, eta = 0.5


def clusters(n_clusters=8, per_cluster=40, dof=9, spread=0.3, separation=60.0, seed=3):
    """Tight clusters (spread << R) whose centres are pairwise far apart (>> 2R)."""
    rng = np.random.default_rng(seed)
    centres = np.zeros((n_clusters, dof))
    for i in range(n_clusters):
        centres[i, i % dof] = separation * (1 + i // dof)
    labels = np.repeat(np.arange(n_clusters), per_cluster)
    samples = centres[labels] + rng.uniform(-spread, spread, (len(labels), dof))
    order = rng.permutation(len(labels))
    return samples[order], labels[order], centres


def hinges(dof: int) -> PostureSpace:
    """A chain of one-channel joints: postures within ±180° of zero are plain vectors of degrees,
    so synthetic clusters test the training rule by itself."""
    return PostureSpace.of((("Xrotation",),) * dof)


def train(samples, params):
    return train_upm(samples, hinges(samples.shape[1]), params, progress=False)


def brute_force_distance_to_data(weights, samples, space=None):
    """Each neuron's distance to its nearest sample, by full pairwise comparison (posture
    distance for a model's rotations, Euclidean for synthetic vectors)."""
    if space is not None:
        return np.array([space.distance(w[None], samples).min() for w in weights])
    diff = weights[:, None, :] - samples[None, :, :]
    return np.sqrt(np.min(np.sum(diff * diff, axis=-1), axis=1))


# --- schedule and parameters -----------------------------------------------------------


def test_defaults_are_the_papers():
    p = UPMParams()
    assert (p.radius, p.learning_rate, p.learning_rate_step, p.neighbourhood, p.neighbourhood_step) == (
        10.0, 0.7, 0.1, 5, 1)


def test_the_default_cap_follows_the_data_within_the_bound():
    from iik_core.posture_map import NEURON_BOUND

    p = UPMParams()
    assert p.max_neurons is None
    assert p.cap(3_343) == 3_343 and p.cap(1) == 1 and p.cap(10 * NEURON_BOUND) == NEURON_BOUND
    assert UPMParams(max_neurons=1700).cap(10 * NEURON_BOUND) == 1700


def test_schedule_is_the_papers_seven_passes():
    schedule = UPMParams().schedule()
    expected = [(0.7, 5), (0.6, 4), (0.5, 3), (0.4, 2), (0.3, 1), (0.2, 0), (0.1, 0)]
    assert len(schedule) == 7
    for (eta, reach), (e_eta, e_reach) in zip(schedule, expected):
        assert eta == pytest.approx(e_eta, abs=1e-12)
        assert reach == e_reach and isinstance(reach, int)
    assert UPMParams(**SINGLE_PASS).schedule() == [(0.5, 5)]
    assert [r for _, r in UPMParams(neighbourhood=2).schedule()] == [2, 1, 0, 0, 0, 0, 0]


@pytest.mark.parametrize(
    "bad",
    [dict(radius=0), dict(radius=-1), dict(learning_rate=0), dict(learning_rate=1.5), dict(learning_rate_step=0),
     dict(neighbourhood=-1), dict(max_neurons=0), dict(neighbour_decay=2), dict(links_per_birth=0)],
)
def test_bad_parameters_are_refused(bad):
    with pytest.raises(ValueError):
        UPMParams(**bad)


def test_training_input_is_checked():
    with pytest.raises(ValueError):
        train_upm(np.zeros((0, 3)), hinges(3), progress=False)
    with pytest.raises(ValueError):
        train_upm(np.array([[0.0, np.nan, 0.0]]), hinges(3), progress=False)
    with pytest.raises(ValueError):
        train_upm(np.array([[0.0, np.inf, 0.0]]), hinges(3), progress=False)


# --- growth rule -----------------------------------------------------------------------


def test_isolated_samples_each_become_a_neuron_with_exactly_their_weights():
    """Samples pairwise much farther apart than R: every one is born as a neuron and stays exactly there."""
    rng = np.random.default_rng(0)
    samples = np.empty((0, 5))
    while len(samples) < 12:  # within ±170° (the hinges' angles), pairwise farther than 6 R
        point = rng.uniform(-170, 170, (1, 5))
        if len(samples) == 0 or np.linalg.norm(samples - point, axis=1).min() > 70.0:
            samples = np.vstack([samples, point])
    gaps = np.linalg.norm(samples[:, None] - samples[None], axis=-1) + 1e9 * np.eye(12)
    assert gaps.min() > 6 * 10.0
    result = train(samples, UPMParams())
    assert result.n_neurons == 12
    # Exactly the samples' weights (the set of rows; birth order is the visiting order).
    np.testing.assert_array_equal(np.unique(result.weights, axis=0), np.unique(samples, axis=0))
    # The first neuron is the first sample.
    np.testing.assert_array_equal(result.weights[0], samples[0])


@pytest.mark.parametrize("distance, neurons", [(10.5, 2), (9.5, 1)])
def test_a_sample_grows_a_neuron_only_when_farther_than_r(distance, neurons):
    samples = np.array([[0.0, 0.0], [distance, 0.0]])
    result = train(samples, UPMParams(radius=10.0, **SINGLE_PASS))
    assert result.n_neurons == neurons
    if neurons == 2:
        np.testing.assert_array_equal(np.unique(result.weights, axis=0), samples)


def test_one_neuron_per_tight_cluster():
    samples, labels, centres = clusters()
    result = train(samples, UPMParams())
    assert result.n_neurons == len(centres)
    # Each neuron belongs to exactly one cluster, and lies inside that cluster's bounding box:
    # born at one of its samples, it only ever moves toward samples of the same cluster.
    owner = np.argmin(np.linalg.norm(result.weights[:, None] - centres[None], axis=-1), axis=1)
    assert sorted(owner.tolist()) == list(range(len(centres)))
    for w, k in zip(result.weights, owner):
        members = samples[labels == k]
        assert np.all(w >= members.min(axis=0) - 1e-12) and np.all(w <= members.max(axis=0) + 1e-12)


# --- the cap ---------------------------------------------------------------------------


def test_cap_stops_growth():
    samples, _, centres = clusters()
    capped = train(samples, UPMParams(max_neurons=5))
    assert capped.n_neurons == 5
    assert capped.graph_indptr.shape == (6,)
    from iik_core.posture_map import audit

    space = hinges(samples.shape[1])
    assert audit(capped, samples, space)["reached_cap"] is True
    assert audit(train(samples, UPMParams()), samples, space)["reached_cap"] is False
    # A cap the map never reaches changes nothing.
    free = train(samples, UPMParams())
    roomy = train(samples, UPMParams(max_neurons=len(centres)))
    np.testing.assert_array_equal(roomy.weights, free.weights)


def test_at_the_cap_a_sample_that_would_grow_updates_its_winner():
    """One neuron at 0 (the first sample); the sample at 100 is farther than R but may not grow.

    One pass with eta = 0.5 in either visiting order: (0 then 100) gives 50, (100 then 0) gives 25.
    """
    samples = np.array([[0.0], [100.0]])
    result = train(samples, UPMParams(max_neurons=1, **SINGLE_PASS))
    assert result.n_neurons == 1
    assert result.weights[0, 0] in (pytest.approx(50.0), pytest.approx(25.0))
    # Without the cap the far sample is a neuron of its own.
    free = train(samples, UPMParams(**SINGLE_PASS))
    np.testing.assert_array_equal(np.sort(free.weights[:, 0]), [0.0, 100.0])


# --- determinism -----------------------------------------------------------------------


def test_training_is_deterministic_byte_for_byte(cmu_training, cmu_model):
    again = train_model("cmu", "right_leg", cmu_training, progress=False)
    np.testing.assert_array_equal(again.posture_map.weights, cmu_model.posture_map.weights)
    np.testing.assert_array_equal(again.posture_map.graph_indices, cmu_model.posture_map.graph_indices)
    assert encode_model(again) == encode_model(cmu_model)


def test_the_seed_is_the_only_source_of_variation():
    samples, _, _ = clusters(n_clusters=3, per_cluster=200, spread=12.0)
    a = train(samples, UPMParams(seed=1))
    b = train(samples, UPMParams(seed=1))
    c = train(samples, UPMParams(seed=2))
    np.testing.assert_array_equal(a.weights, b.weights)
    assert a.weights.shape != c.weights.shape or not np.array_equal(a.weights, c.weights)


# --- the validity audit ----------------------------------------------------------------


def test_every_neuron_lies_within_r_of_a_training_posture(cmu_training, cmu_model):
    weights = cmu_model.posture_map.weights
    distance = brute_force_distance_to_data(weights, cmu_training.coords, cmu_model.space)
    radius = cmu_model.posture_map.params.radius
    assert np.all(distance <= radius + 1e-9)
    report = audit(cmu_model.posture_map, cmu_training.coords, cmu_model.space)
    assert report["neurons"] == len(weights)
    assert report["radius"] == radius
    assert report["max_distance_to_data"] == pytest.approx(distance.max(), rel=1e-9, abs=1e-12)
    assert report["mean_distance_to_data"] == pytest.approx(distance.mean(), rel=1e-9, abs=1e-12)
    assert report["neurons_beyond_radius"] == 0 and report["valid"] is True
    # The model stores the audit in its metadata.
    assert cmu_model.audit == report


def test_audit_counts_neurons_beyond_r_when_the_cap_pulls_winners_away():
    samples, _, _ = clusters()
    capped = train(samples, UPMParams(max_neurons=3))
    distance = brute_force_distance_to_data(capped.weights, samples)
    report = audit(capped, samples, hinges(samples.shape[1]))
    beyond = int(np.count_nonzero(distance > capped.params.radius))
    assert report["neurons_beyond_radius"] == beyond
    assert report["valid"] is (beyond == 0)
    assert report["max_distance_to_data"] == pytest.approx(distance.max())
    # Three neurons for eight clusters 60 apart: winners serving several clusters end up between them.
    assert beyond >= 1


def test_map_is_much_smaller_than_the_data_and_covers_it(cmu_training, cmu_model):
    """Every training posture has a neuron within 2R (each sample grew one or was within R of one)."""
    weights = cmu_model.posture_map.weights
    assert 1 < len(weights) < len(cmu_training.coords)
    coverage = brute_force_distance_to_data(cmu_training.coords, weights, cmu_model.space)
    assert coverage.max() <= 2 * cmu_model.posture_map.params.radius


# --- the neighbour graph ---------------------------------------------------------------


def graph_sets(posture_map):
    return [set(posture_map.neighbours(i).tolist()) for i in range(posture_map.n_neurons)]


def check_graph(posture_map):
    n = posture_map.n_neurons
    indptr, indices = posture_map.graph_indptr, posture_map.graph_indices
    assert indptr.shape == (n + 1,) and indptr[0] == 0 and indptr[-1] == len(indices)
    assert np.all(np.diff(indptr) >= 0)
    assert np.all((indices >= 0) & (indices < n))
    links = graph_sets(posture_map)
    for i, others in enumerate(links):
        assert i not in others, f"neuron {i} links to itself"
        assert len(others) == indptr[i + 1] - indptr[i], f"neuron {i} has a repeated link"
        for j in others:
            assert i in links[j], f"link {i}->{j} is not symmetric"
    seen, queue = {0}, deque([0])
    while queue:
        for j in links[queue.popleft()]:
            if j not in seen:
                seen.add(j)
                queue.append(j)
    assert len(seen) == n, f"graph not connected: {n - len(seen)} neurons unreachable from neuron 0"


def test_graph_is_symmetric_and_connected(cmu_model):
    check_graph(cmu_model.posture_map)
    assert len(cmu_model.posture_map.graph_indices) >= 2 * (cmu_model.posture_map.n_neurons - 1)


def test_graph_is_connected_for_separate_clusters_too():
    samples, _, _ = clusters()
    check_graph(train(samples, UPMParams()))


def test_graph_links_similar_postures(cmu_model):
    """Neighbours are close postures: the median link is far shorter than the median pair of neurons."""
    w, space = cmu_model.posture_map.weights, cmu_model.space
    links = np.array([(i, j) for i, others in enumerate(graph_sets(cmu_model.posture_map)) for j in others if i < j])
    link_length = np.median(space.distance(w[links[:, 0]], w[links[:, 1]]))
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, len(w), 2000), rng.integers(0, len(w), 2000)
    assert link_length < 0.5 * np.median(space.distance(w[a], w[b]))


def test_progress_off_a_terminal_is_plain_lines_at_most_every_few_seconds(monkeypatch, capsys):
    import iik_core.posture_map as posture_map

    samples, _, _ = clusters()
    train_upm(samples, hinges(samples.shape[1]), UPMParams(), progress=True)
    assert capsys.readouterr().err == ""  # a short training off a terminal says nothing
    monkeypatch.setattr(posture_map, "LINE_EVERY_S", 0.0)
    train_upm(samples, hinges(samples.shape[1]), UPMParams(), progress=True)
    lines = capsys.readouterr().err.splitlines()
    passes = len(UPMParams().schedule())
    assert len(lines) == passes and all(line.startswith("training: pass ") for line in lines)
    assert lines[-1].startswith(f"training: pass {passes}/{passes}, ")
    train_upm(samples, hinges(samples.shape[1]), UPMParams(), progress=None)
    assert capsys.readouterr().err == ""
