"""Direct modeling: the σ̂ head learns heteroscedastic noise; the base network never changes."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from scipy.stats import spearmanr
from torch import nn

from hcp.depth_up import DepthStdHead, UncertainDepthModel, fit_std_head


def true_sigma(depth: torch.Tensor) -> torch.Tensor:
    """Noise of the toy depth network: 0.13 m at 2 m, 2.05 m at 50 m."""
    return 0.05 + 0.04 * depth


def toy_frames(n_frames: int, generator: torch.Generator, size: int = 24):
    """Frames whose image holds a distance cue (channel 0) and a noisy depth reading (1)."""
    depth = torch.rand(n_frames, size, size, generator=generator) * 48 + 2
    noisy = depth + true_sigma(depth) * torch.randn(n_frames, size, size, generator=generator)
    image = torch.stack([depth / 50, noisy], 1)
    return image, depth


class ToyDepthNetwork(nn.Module):
    """Returns the image's noisy depth channel through a conv and an (identity) BatchNorm."""

    def __init__(self) -> None:
        super().__init__()
        self.select = nn.Conv2d(2, 1, 1)
        self.norm = nn.BatchNorm2d(1)
        self.dropout = nn.Dropout(0.5)
        with torch.no_grad():
            self.select.weight.copy_(torch.tensor([0.0, 1.0]).reshape(1, 2, 1, 1))
            self.select.bias.zero_()

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        return self.dropout(self.norm(self.select(image)))


def _snapshot(module: nn.Module) -> dict[str, torch.Tensor]:
    return {name: value.clone() for name, value in module.state_dict().items()}


def test_head_recovers_heteroscedastic_sigma_and_base_is_untouched():
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(0)
    base = ToyDepthNetwork()
    before = _snapshot(base)
    head = DepthStdHead(in_channels=3, hidden_channels=16, num_layers=3, kernel_size=1,
                        min_sigma=0.01)
    model = UncertainDepthModel(base, head)
    batches = [toy_frames(8, generator) for _ in range(4)]
    history = fit_std_head(model, batches, epochs=60, lr=1e-2)
    assert len(history) == 240
    assert np.mean(history[-8:]) < np.mean(history[:8])

    image, depth = toy_frames(8, generator)
    with torch.no_grad():
        mean, sigma = model(image)
    rho = spearmanr(sigma.reshape(-1).numpy(), true_sigma(depth).reshape(-1).numpy()).statistic
    standardized = ((depth - mean) / sigma).reshape(-1)
    assert rho >= 0.9
    assert 0.85 <= float(standardized.std()) <= 1.15

    after = base.state_dict()
    assert before.keys() == after.keys()
    for name, value in before.items():
        assert torch.equal(value, after[name]), name  # bit-identical, buffers included


def test_train_mode_keeps_the_base_in_eval_and_frozen():
    base = ToyDepthNetwork()
    model = UncertainDepthModel(base, DepthStdHead(in_channels=3))
    model.train()
    assert model.head.training and not base.training and not base.norm.training
    assert all(not p.requires_grad for p in base.parameters())
    assert all(p.requires_grad for p in model.head.parameters())
    image = torch.rand(2, 2, 5, 5)
    first, _ = model(image)
    second, _ = model(image)
    torch.testing.assert_close(first, second)  # dropout off: the base is deterministic
    torch.testing.assert_close(first, image[:, 1])


def test_head_starts_at_initial_sigma_and_respects_the_floor():
    head = DepthStdHead(in_channels=2, initial_sigma=0.7, min_sigma=0.05)
    sigma = head(torch.randn(3, 2, 6, 7))
    torch.testing.assert_close(sigma, torch.full((3, 6, 7), 0.7))
    with torch.no_grad():
        head.layers[-1].bias.fill_(-1e4)
    assert float(head(torch.randn(1, 2, 3, 3)).detach().min()) == pytest.approx(0.05)


def test_forward_accepts_base_output_without_channel_axis():
    class SqueezedBase(nn.Module):
        def forward(self, image):
            return image[:, 0] + 1.0

    model = UncertainDepthModel(SqueezedBase(), DepthStdHead(in_channels=2))
    mean, sigma = model(torch.zeros(2, 1, 4, 4))
    assert mean.shape == sigma.shape == (2, 4, 4)
    torch.testing.assert_close(mean, torch.ones(2, 4, 4))


def test_bad_base_output_raises():
    class WrongBase(nn.Module):
        def forward(self, image):
            return image

    model = UncertainDepthModel(WrongBase(), DepthStdHead(in_channels=4))
    with pytest.raises(ValueError, match="base: expected depth"):
        model(torch.zeros(1, 2, 4, 4))


def test_image_must_be_four_dimensional():
    model = UncertainDepthModel(ToyDepthNetwork(), DepthStdHead(in_channels=3))
    with pytest.raises(ValueError, match="image"):
        model(torch.zeros(2, 5, 5))


def test_one_shot_iterator_for_several_epochs_raises():
    model = UncertainDepthModel(ToyDepthNetwork(), DepthStdHead(in_channels=3))
    batches = iter([toy_frames(1, torch.Generator().manual_seed(0))])
    with pytest.raises(ValueError, match="batches"):
        fit_std_head(model, batches, epochs=2)


def test_bad_batch_item_raises():
    model = UncertainDepthModel(ToyDepthNetwork(), DepthStdHead(in_channels=3))
    with pytest.raises(ValueError, match="batches: item 0"):
        fit_std_head(model, [(torch.zeros(1, 2, 3, 3),)])


def test_fit_with_a_mask_and_progress_bar():
    generator = torch.Generator().manual_seed(3)
    image, depth = toy_frames(2, generator, size=8)
    mask = torch.rand(2, 8, 8, generator=generator) > 0.3
    model = UncertainDepthModel(ToyDepthNetwork(), DepthStdHead(in_channels=3))
    head_before = copy.deepcopy(model.head.state_dict())
    history = fit_std_head(model, [(image, depth, mask)], epochs=2, progress=True)
    assert len(history) == 2 and all(np.isfinite(history))
    assert any(not torch.equal(head_before[k], v) for k, v in model.head.state_dict().items())


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"in_channels": 0}, "in_channels"),
        ({"in_channels": 2, "kernel_size": 2}, "kernel_size"),
        ({"in_channels": 2, "min_sigma": 0.0}, "min_sigma"),
        ({"in_channels": 2, "initial_sigma": 1e-4}, "initial_sigma"),
        ({"in_channels": 2, "num_layers": 0}, "num_layers"),
    ],
)
def test_bad_head_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        DepthStdHead(**kwargs)


@pytest.mark.parametrize("kwargs, name", [({"epochs": 0}, "epochs"), ({"lr": -1.0}, "lr")])
def test_bad_fit_arguments(kwargs, name):
    model = UncertainDepthModel(ToyDepthNetwork(), DepthStdHead(in_channels=3))
    with pytest.raises(ValueError, match=name):
        fit_std_head(model, [], **kwargs)
