"""The diffusion policy's building blocks: normaliser, U-Net, encoders, point sampling, config."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from torch import nn

from egoshot.policies.diffusion import DiffusionConfig
from egoshot.policies.encoders import DP3Encoder, PointNetEncoder, StateEncoder, make_point_encoder, sample_points
from egoshot.policies.normalizer import RangeNormalizer
from egoshot.policies.unet import ConditionalUnet1D, MatmulConv1d


def test_normalizer_maps_the_data_range_to_minus_one_one_and_back():
    x = torch.tensor([[0.0, -2.0, 5.0], [1.0, 2.0, 5.0], [0.5, 0.0, 5.0]])  # the last dimension is constant
    norm = RangeNormalizer(3).fit(x)
    y = norm.normalize(x)
    assert torch.allclose(y[:, :2].amin(0), torch.tensor([-1.0, -1.0]))
    assert torch.allclose(y[:, :2].amax(0), torch.tensor([1.0, 1.0]))
    assert torch.equal(y[:, 2], torch.zeros(3)) and torch.isfinite(y).all()
    assert torch.allclose(norm.unnormalize(y), x)
    assert set(norm.state_dict()) == {"min", "max"}


def test_normalizer_fits_over_all_leading_dimensions():
    x = torch.randn(4, 5, 2)
    norm = RangeNormalizer(2).fit(x)
    assert torch.equal(norm.min, x.reshape(-1, 2).amin(0)) and torch.equal(norm.max, x.reshape(-1, 2).amax(0))


@pytest.mark.parametrize("kernel_size, stride, padding", [(5, 1, 2), (3, 2, 1), (1, 1, 0)])
def test_matmul_conv_equals_conv1d(kernel_size, stride, padding):
    torch.manual_seed(0)
    conv = MatmulConv1d(6, 8, kernel_size, stride=stride, padding=padding)
    reference = nn.Conv1d(6, 8, kernel_size, stride=stride, padding=padding)
    reference.load_state_dict(conv.state_dict())
    x = torch.randn(3, 6, 16)
    assert torch.allclose(conv(x), reference(x), atol=1e-5)


@pytest.mark.parametrize("horizon", [16, 8, 32])
def test_unet_keeps_the_sequence_shape(horizon):
    unet = ConditionalUnet1D(input_dim=7, global_cond_dim=20)
    sample = torch.randn(2, horizon, 7)
    out = unet(sample, torch.tensor([0, 99]), torch.randn(2, 20))
    assert out.shape == sample.shape and torch.isfinite(out).all()
    assert unet(sample, 5, torch.randn(2, 20)).shape == sample.shape  # an int step serves the whole batch


def test_unet_depends_on_step_and_condition():
    torch.manual_seed(0)
    unet = ConditionalUnet1D(input_dim=3, global_cond_dim=4, down_dims=(16, 32))
    x, cond = torch.randn(1, 16, 3), torch.randn(1, 4)
    assert not torch.allclose(unet(x, 1, cond), unet(x, 50, cond))
    assert not torch.allclose(unet(x, 1, cond), unet(x, 1, cond + 1))


def test_encoders_shapes():
    points = torch.randn(2, 100, 3)
    assert DP3Encoder(32)(points).shape == (2, 32)
    assert PointNetEncoder(32)(points).shape == (2, 32)
    assert StateEncoder(11, 32)(torch.randn(2, 11)).shape == (2, 32)


def test_dp3_encoder_has_the_papers_layers():
    leaves = [m for m in DP3Encoder(64).modules() if not list(m.children())]
    described = [(type(m).__name__, (m.in_features, m.out_features) if isinstance(m, nn.Linear)
                  else tuple(m.normalized_shape) if isinstance(m, nn.LayerNorm) else None) for m in leaves]
    assert described == [
        ("Linear", (3, 64)), ("LayerNorm", (64,)), ("ReLU", None),
        ("Linear", (64, 128)), ("LayerNorm", (128,)), ("ReLU", None),
        ("Linear", (128, 256)), ("LayerNorm", (256,)), ("ReLU", None),
        ("Linear", (256, 64)), ("LayerNorm", (64,))]


def test_pointnet_and_state_encoder_layers():
    linears = [(m.in_features, m.out_features) for m in PointNetEncoder(64).modules() if isinstance(m, nn.Linear)]
    assert linears == [(3, 64), (64, 128), (128, 256), (256, 64)]
    assert not any(isinstance(m, (nn.LayerNorm, nn.BatchNorm1d)) for m in PointNetEncoder(64).modules())
    assert [(m.in_features, m.out_features) for m in StateEncoder(11).modules() if isinstance(m, nn.Linear)] \
        == [(11, 64), (64, 64)]


def test_make_point_encoder():
    assert isinstance(make_point_encoder("dp3", 8), DP3Encoder)
    assert isinstance(make_point_encoder("pointnet", 8), PointNetEncoder)
    assert make_point_encoder("none", 8) is None
    with pytest.raises(ValueError, match="dp3, pointnet, none"):
        make_point_encoder("pointnet++", 8)


def test_sample_points_is_an_exact_size_subset_of_the_cropped_cloud():
    points = np.random.default_rng(0).uniform(-1, 1, (2000, 3)).astype(np.float32)
    out = sample_points(points, 64)
    assert out.shape == (64, 3) and out.dtype == np.float32
    assert len(np.unique(out, axis=0)) == 64
    assert (np.abs(out[:, None] - points[None]).max(-1).min(1) == 0).all()  # every sample is an input point
    np.testing.assert_array_equal(out, sample_points(points, 64))  # deterministic
    lo, hi = np.array([0.0, -0.5, -1.0]), np.array([1.0, 0.5, 0.0])
    cropped = sample_points(points, 64, (lo, hi))
    assert cropped.shape == (64, 3) and ((cropped >= lo) & (cropped <= hi)).all()


def test_sample_points_repeats_a_small_cloud_and_rejects_an_empty_one():
    points = np.arange(15, dtype=np.float32).reshape(5, 3)
    out = sample_points(points, 12)
    assert out.shape == (12, 3)
    np.testing.assert_array_equal(out[:5], points)
    np.testing.assert_array_equal(out[5:10], points)
    with pytest.raises(ValueError, match="no points"):
        sample_points(np.zeros((0, 3)), 8)
    with pytest.raises(ValueError, match="crop box"):
        sample_points(points, 8, (np.full(3, 100.0), np.full(3, 101.0)))


def test_config_round_trips_through_json_and_validates():
    config = DiffusionConfig(down_dims=(32, 64), encoder="pointnet")
    again = DiffusionConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert again == config and isinstance(again.down_dims, tuple)
    with pytest.raises(ValueError, match="num_inference_steps"):
        DiffusionConfig(num_inference_steps=11)
    with pytest.raises(ValueError, match="encoder"):
        DiffusionConfig(encoder="resnet")
    with pytest.raises(ValueError, match="horizon"):
        DiffusionConfig(horizon=10, down_dims=(16, 32, 64))
    with pytest.raises(ValueError, match="unknown"):
        DiffusionConfig.from_dict({**config.to_dict(), "dropout": 0.1})
    assert dataclasses.replace(config, num_inference_steps=5).num_inference_steps == 5
