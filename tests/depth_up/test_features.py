"""PSS: the depth-feature encoder and the fusion with image features."""

from __future__ import annotations

import pytest
import torch

from hcp.depth_up import DepthFeatureEncoder, fuse_depth_features, parameter_count

#: torchvision's resnet18() has 11,689,512 parameters, 513,000 of them in the fc layer.
RESNET18_WITHOUT_FC = 11_689_512 - 513_000


def test_same_parameter_count_as_resnet18():
    assert parameter_count(DepthFeatureEncoder(in_channels=3, out_channels=None)) == (
        RESNET18_WITHOUT_FC
    )
    # 2 input channels (d̂, σ̂) remove 64 * 7 * 7 stem weights; the projection adds 512*128+128
    default = DepthFeatureEncoder()
    assert parameter_count(default) == RESNET18_WITHOUT_FC - 64 * 49 + 512 * 128 + 128


@pytest.mark.parametrize("stride", [4, 8, 16, 32])
def test_output_stride_and_channels(stride):
    encoder = DepthFeatureEncoder(base_channels=8, out_channels=24, output_stride=stride).eval()
    features = encoder(torch.rand(2, 2, 64, 96))
    assert features.shape == (2, 24, 64 // stride, 96 // stride)
    # dilation, not extra parameters, buys the finer strides
    assert parameter_count(encoder) == parameter_count(
        DepthFeatureEncoder(base_channels=8, out_channels=24, output_stride=32)
    )


def test_no_projection_keeps_the_last_stage_width():
    encoder = DepthFeatureEncoder(base_channels=8, out_channels=None)
    assert encoder.out_channels == 64
    assert encoder(torch.rand(1, 2, 32, 32)).shape == (1, 64, 2, 2)


def test_gradients_reach_the_stem():
    encoder = DepthFeatureEncoder(base_channels=8, out_channels=8)
    encoder(torch.rand(2, 2, 32, 32)).square().mean().backward()
    assert float(encoder.stem[0].weight.grad.abs().sum()) > 0


def test_trainable_only_count():
    encoder = DepthFeatureEncoder(base_channels=8, out_channels=8)
    encoder.stem.requires_grad_(False)
    frozen = sum(p.numel() for p in encoder.stem.parameters())
    assert parameter_count(encoder, trainable_only=True) == parameter_count(encoder) - frozen


def test_fuse_concatenates_and_resizes():
    image = torch.rand(2, 5, 12, 20)
    depth = torch.rand(2, 3, 6, 10)
    fused = fuse_depth_features(image, depth)
    assert fused.shape == (2, 8, 12, 20)
    torch.testing.assert_close(fused[:, :5], image)
    expected = torch.nn.functional.interpolate(depth, size=(12, 20), mode="bilinear",
                                               align_corners=False)
    torch.testing.assert_close(fused[:, 5:], expected)
    same = fuse_depth_features(image, torch.rand(2, 3, 12, 20))
    assert same.shape == (2, 8, 12, 20)


def test_fuse_batch_mismatch_raises():
    with pytest.raises(ValueError, match="depth_features: batch size"):
        fuse_depth_features(torch.rand(2, 5, 4, 4), torch.rand(3, 3, 4, 4))


def test_fuse_wrong_rank_raises():
    with pytest.raises(ValueError, match="image_features"):
        fuse_depth_features(torch.rand(5, 4, 4), torch.rand(1, 3, 4, 4))


@pytest.mark.parametrize(
    "kwargs, name",
    [({"output_stride": 12}, "output_stride"), ({"in_channels": 0}, "in_channels"),
     ({"out_channels": 0}, "out_channels"), ({"base_channels": 2.5}, "base_channels")],
)
def test_bad_encoder_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        DepthFeatureEncoder(**kwargs)


def test_encoder_rejects_wrong_rank():
    with pytest.raises(ValueError, match="maps"):
        DepthFeatureEncoder(base_channels=8)(torch.rand(2, 32, 32))
