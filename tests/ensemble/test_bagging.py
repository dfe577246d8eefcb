"""Contrastive morphology bagging: the encoder's loss, the weights, the composition."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from egoshot.ensemble.bagging import Ensemble, bagging_weights, compose, primitive_progress
from egoshot.ensemble.morphology import MorphologyConfig, MorphologyEncoder, augment, nt_xent, train_morphology
from egoshot.policies.diffusion.configuration import DiffusionConfig
from egoshot.policies.diffusion.modeling import DiffusionPolicy


def shape_cloud(kind: str, size: float, rng: np.random.Generator, n: int = 600) -> np.ndarray:
    """Surface points of a box, a cylinder or a sphere standing on the table (z from 0)."""
    if kind == "box":
        p = rng.uniform(-1, 1, (n, 3))
        axis = rng.integers(0, 3, n)
        p[np.arange(n), axis] = np.sign(p[np.arange(n), axis])
        p *= [size, 0.5 * size, 0.7 * size]
    elif kind == "cylinder":
        a, z = rng.uniform(0, 2 * np.pi, n), rng.uniform(-1, 1, n)
        p = np.stack([0.4 * size * np.cos(a), 0.4 * size * np.sin(a), 1.5 * size * z], axis=1)
    else:
        p = rng.normal(size=(n, 3))
        p = size * p / np.linalg.norm(p, axis=1, keepdims=True)
    return (p - [0, 0, p[:, 2].min()]).astype(np.float32)


def test_nt_xent_matches_the_formula():
    g = torch.Generator().manual_seed(0)
    z1, z2 = torch.randn(3, 5, generator=g), torch.randn(3, 5, generator=g)
    z = F.normalize(torch.cat([z1, z2]), dim=-1)
    tau, n, total = 0.5, 3, 0.0
    for i in range(2 * n):
        j = (i + n) % (2 * n)
        denom = sum(math.exp(float(z[i] @ z[k]) / tau) for k in range(2 * n) if k != i)
        total += -math.log(math.exp(float(z[i] @ z[j]) / tau) / denom)
    assert nt_xent(z1, z2, tau).item() == pytest.approx(total / (2 * n), rel=1e-5)
    assert nt_xent(z1, z1, 0.1) < nt_xent(z1, -z1, 0.1)  # matched views score better


def test_augment_keeps_the_table_below_and_changes_the_view():
    cloud = torch.from_numpy(shape_cloud("box", 0.05, np.random.default_rng(0)))[None]
    view = augment(cloud, MorphologyConfig(), torch.Generator().manual_seed(1))
    assert view.shape == cloud.shape and not torch.allclose(view, cloud)
    assert view[..., 2].min() > -0.01  # z is scaled and jittered, never flipped


def test_trained_encoder_tells_shapes_apart():
    rng = np.random.default_rng(0)
    kinds = ("box", "cylinder", "sphere")
    clouds = [shape_cloud(k, s, rng) for k in kinds for s in (0.03, 0.04, 0.05, 0.06)]
    config = MorphologyConfig(steps=150, batch_size=12, n_points=128)
    encoder, losses = train_morphology(clouds, config)
    assert np.mean(losses[-20:]) < 0.7 * np.mean(losses[:20])
    # New samples of the shapes: each is most like its own kind's prototype.
    protos = torch.stack([encoder.embed([shape_cloud(k, 0.045, rng)])[0] for k in kinds])
    right = 0
    for i, k in enumerate(kinds):
        for s in (0.035, 0.055):
            w = bagging_weights(encoder.embed(shape_cloud(k, s, rng))[0], protos, config.temperature)
            right += int(torch.argmax(w)) == i
    assert right >= 5  # of 6


def test_encoder_round_trips(tmp_path):
    encoder = MorphologyEncoder(MorphologyConfig(n_points=64))
    cloud = shape_cloud("sphere", 0.03, np.random.default_rng(0))
    encoder.save(tmp_path / "m")
    again = MorphologyEncoder.load(tmp_path / "m")
    assert torch.allclose(encoder.embed(cloud), again.embed(cloud))


def test_weights_are_a_softmax_of_cosine_similarities():
    protos = torch.tensor([[1.0, 0.0], [0.0, 2.0], [-1.0, -1.0]])
    observed = torch.tensor([3.0, 1.0])
    cos = torch.tensor([3 / math.sqrt(10), 1 / math.sqrt(10), -4 / math.sqrt(20)])
    w = bagging_weights(observed, protos, 0.1)
    assert torch.allclose(w, torch.exp(cos / 0.1) / torch.exp(cos / 0.1).sum())
    assert w.sum().item() == pytest.approx(1.0) and int(torch.argmax(w)) == 0


def test_a_member_with_several_prototypes_is_as_near_as_its_nearest():
    """The egocentric member learnt each demo object: a cloud like any one of them is near it, however
    unlike each other they are (their mean would be near neither)."""
    protos = torch.tensor([[1.0, 0.6], [1.0, 0.0], [0.0, 1.0]])  # member 0: one; member 1: two
    owners = torch.tensor([0, 1, 1])
    for observed in (torch.tensor([1.0, 0.05]), torch.tensor([0.05, 1.0])):
        cos = F.cosine_similarity(protos, observed[None], dim=-1)
        nearest = torch.stack([cos[0], cos[1:].max()])
        w = bagging_weights(observed, protos, 0.1, owners)
        assert torch.allclose(w, torch.softmax(nearest / 0.1, dim=0)) and w[1] > 0.5
    mean = F.normalize(protos[1:].mean(dim=0), dim=0)  # the old one-per-member prototype: member 0 wins
    assert bagging_weights(torch.tensor([1.0, 0.05]), torch.stack([protos[0], mean]), 0.1)[0] > 0.5


def test_composition_is_a_weighted_vector_sum_with_the_top_members_rotation():
    actions = torch.zeros(2, 4, 7)
    actions[0, :, :3] = torch.tensor([0.1, 0.0, 0.0])
    actions[1, :, :3] = torch.tensor([0.0, 0.2, 0.0])
    actions[0, :, 3:6], actions[1, :, 3:6] = 1.0, -1.0
    actions[1, :, 6] = 1.0
    out = compose(actions, torch.tensor([0.25, 0.75]))
    assert torch.allclose(out[:, :3], torch.tensor([0.025, 0.15, 0.0]).expand(4, 3))
    assert torch.all(out[:, 3:6] == -1.0) and torch.all(out[:, 6] == 1.0)  # member 1 weighs most


def _two_tiny_members():
    torch.manual_seed(0)
    config = DiffusionConfig(down_dims=(16, 32), n_points=64)
    policies = [DiffusionPolicy(config) for _ in range(2)]
    for p in policies:
        p.fit_normalizers(torch.rand(10, 3), torch.rand(10, config.state_dim), torch.rand(10, 7))
    return config, policies, MorphologyEncoder(MorphologyConfig(n_points=64))


def test_ensemble_recomputes_the_weights_every_step():
    config, policies, encoder = _two_tiny_members()
    rng = np.random.default_rng(0)
    box, ball = shape_cloud("box", 0.05, rng, 64), shape_cloud("sphere", 0.03, rng, 64)
    ensemble = Ensemble(policies, encoder.embed([box, ball]), encoder)
    state = torch.zeros(1, 2, config.state_dim)
    seen = []
    for cloud in (box, ball):
        points = torch.from_numpy(cloud)[None, None].expand(1, 2, -1, -1)
        out = ensemble.predict_action(points, state, generator=torch.Generator().manual_seed(0))
        assert out.shape == (1, config.horizon, 7)
        seen.append(ensemble.last_weights)
        assert torch.allclose(ensemble.last_weights, ensemble.weights(cloud))
    assert seen[0][0] > seen[0][1] and seen[1][1] > seen[1][0]  # each cloud favours its own prototype


def test_a_primitive_member_sees_the_progress_of_the_primitive_the_phase_is():
    """pull-drawer's five phases (four events): the task's progress 0, 0.25, 0.5, 0.75, 1 with the
    gripper open, closed, open, closed, open reads, to a member that learnt two-event primitives,
    before the grasp, holding, before the grasp, holding, done."""
    state = torch.zeros(5, 11)
    state[:, -2] = torch.tensor([0.0, 1.0, 0.0, 1.0, 0.0])
    state[:, -1] = torch.tensor([0.0, 0.25, 0.5, 0.75, 1.0])
    out = primitive_progress(state)
    assert out[:, -1].tolist() == [0.0, 0.5, 0.0, 0.5, 1.0]
    assert torch.equal(out[:, :-1], state[:, :-1]) and state[2, -1] == 0.5  # the rest, and the input, untouched


def test_ensemble_gives_only_its_primitive_members_their_primitives_progress():
    config, policies, encoder = _two_tiny_members()
    cloud = shape_cloud("box", 0.05, np.random.default_rng(0), 64)
    ensemble = Ensemble(policies, encoder.embed([cloud, cloud]), encoder, primitive=[True, False])
    seen = []
    ensemble.batch.predict_action = lambda points, states, generator=None: seen.append(states) or torch.zeros(
        2, 1, config.horizon, 7)
    state = torch.zeros(1, 2, config.state_dim)
    state[..., -1] = 0.5  # the task half done, the gripper open: before the primitive's grasp
    ensemble.predict_action(torch.from_numpy(cloud)[None, None].expand(1, 2, -1, -1), state)
    assert seen[0].shape == (2, 1, 2, config.state_dim)
    assert torch.all(seen[0][0, ..., -1] == 0.0) and torch.all(seen[0][1, ..., -1] == 0.5)


def test_ensemble_saves_inside_the_bundle_and_loads(tmp_path, pick_and_place_demo):
    """Built from the bundle's own policy alone (no pretrained groups, for speed), the ensemble is saved
    under bundle/ensemble and loads to the same weights for an observed cloud."""
    from egoshot.data.proliferate import demo_phases
    from egoshot.ensemble.build import build_ensemble, load_ensemble
    from egoshot.policies.bundle import Bundle

    phases = demo_phases(pick_and_place_demo)
    torch.manual_seed(0)
    policy = DiffusionPolicy(DiffusionConfig(n_points=64, down_dims=(16, 32), feature_dim=16, step_embed_dim=16))
    bundle = Bundle(policy=policy, references=phases.references, clouds=phases.clouds, facing=phases.facing,
                    keyposes=phases.keyposes())
    built = build_ensemble(bundle, tmp_path, groups={}, morphology=MorphologyConfig(steps=5, n_points=64))
    loaded = load_ensemble(bundle, tmp_path)
    cloud = phases.clouds["cube"]
    assert loaded.names == ["egocentric"] and torch.allclose(built.weights(cloud), loaded.weights(cloud))
