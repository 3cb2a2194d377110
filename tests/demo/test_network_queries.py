"""The occupancy network's architecture options: depth query proposals, position channels and
the 3D head's levels (the voxformer-like family's levers)."""

import itertools

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from hcp.demo.config import QUERY_MODES, TrainConfig, family_config  # noqa: E402
from hcp.demo.data import voxel_projection  # noqa: E402
from hcp.demo.network import OccupancyNetwork, train_occupancy  # noqa: E402
from hcp.demo.training import build_network, default_weights_dir  # noqa: E402

PROJECTION = voxel_projection(TrainConfig(downscale=16))
IMAGE_SHAPE = (24, 78)


def _net(**options):
    torch.manual_seed(0)
    net = OccupancyNetwork(PROJECTION, 20, 4, 2, 4, pgc=False, pss=False, **options)
    return net.eval()


def _inputs(seed, batch=1, grid=None):
    generator = torch.Generator().manual_seed(seed)
    image = torch.rand(batch, 3, *IMAGE_SHAPE, generator=generator)
    if grid is None:
        grid = (torch.rand(batch, 64, 64, 8, generator=generator) < 0.05).to(torch.float32)
    depth = torch.rand(batch, *IMAGE_SHAPE, generator=generator) * 30
    sigma = torch.rand(batch, *IMAGE_SHAPE, generator=generator)
    return image, grid, depth, sigma


def _dilation_reference(grid: np.ndarray, radius: int) -> np.ndarray:
    """Max over the (2r+1)^3 cube around each voxel, one shifted copy per offset."""
    padded = np.pad(grid, [(0, 0)] + [(radius, radius)] * 3, constant_values=-np.inf)
    out = np.full(grid.shape, -np.inf)
    x, y, z = grid.shape[1:]
    for dx, dy, dz in itertools.product(range(2 * radius + 1), repeat=3):
        out = np.maximum(out, padded[:, dx:dx + x, dy:dy + y, dz:dz + z])
    return out


@pytest.mark.parametrize("radius", [0, 1, 2])
def test_query_mask_is_the_grid_dilated_by_the_radius(radius):
    rng = np.random.default_rng(radius)
    grid = np.where(rng.random((2, 64, 64, 8)) < 0.02, rng.random((2, 64, 64, 8)), 0.0)
    net = _net(queries="depth", proposal_radius=radius)
    mask = net.query_mask(torch.from_numpy(grid.astype(np.float32)))
    assert mask.shape == (2, 1, 64, 64, 8)
    np.testing.assert_array_equal(mask[:, 0].numpy(),
                                  _dilation_reference(grid, radius).astype(np.float32))


def test_dense_queries_mask_nothing():
    grid = torch.zeros(1, 64, 64, 8)
    assert bool((_net().query_mask(grid) == 1).all())


def test_without_proposals_the_image_does_not_reach_the_head():
    net = _net(queries="depth", proposal_radius=1)
    empty = torch.zeros(1, 64, 64, 8)
    with torch.no_grad():
        first = net(*_inputs(1, grid=empty))
        second = net(*_inputs(2, grid=empty))
    torch.testing.assert_close(first, second, rtol=0, atol=0)
    dense = _net()
    with torch.no_grad():
        assert not torch.equal(dense(*_inputs(1, grid=empty)), dense(*_inputs(2, grid=empty)))


def test_proposals_let_the_image_through_only_where_they_reach():
    # One proposed voxel: changing the image changes the logits near it and nowhere far off
    # (the head at levels=0 sees three voxels across, the classifier one; a tiny net's
    # ReLUs may hide the change at some of them).
    net = _net(queries="depth", proposal_radius=0, head_levels=0)
    in_view = torch.nonzero(PROJECTION.in_view.reshape(64, 64, 8))
    voxel = tuple(int(v) for v in in_view[len(in_view) // 2])
    grid = torch.zeros(1, 64, 64, 8)
    grid[(0, *voxel)] = 1.0
    image_a, _, depth, sigma = _inputs(3, grid=grid)
    image_b = torch.rand(image_a.shape, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        changed = (net(image_a, grid, depth, sigma) != net(image_b, grid, depth, sigma)).any(1)
    rows = torch.nonzero(changed[0])
    assert len(rows) > 0
    assert int((rows - torch.tensor(voxel)).abs().max()) <= 1


@pytest.mark.parametrize("levels", [0, 1, 2])
@pytest.mark.parametrize("position", [True, False])
def test_every_head_predicts_the_volume_and_trains_on_crops(levels, position):
    net = _net(queries="depth", head_levels=levels, position_channels=position)
    with torch.no_grad():
        logits = net(*_inputs(5, batch=2))
    assert logits.shape == (2, 20, 64, 64, 8)
    assert net.head.inputs.num_features == 1 + 4 + 2 * position

    class Frames:
        images, depth_hat = _inputs(6, batch=3)[0], _inputs(6, batch=3)[2]
        labels = np.random.default_rng(0).integers(0, 20, (3, 64, 64, 8)).astype(np.uint8)

        def __len__(self):
            return 3

    grids = _inputs(7, batch=3)[1]
    losses = train_occupancy(net, Frames(), grids, torch.rand(3, *IMAGE_SHAPE),
                             torch.ones(20), steps=2, batch=2, crop_size=16, lr=1e-2,
                             weight_decay=0.0, seed=0)
    assert len(losses) == 2 and all(np.isfinite(losses))


def test_the_default_architecture_still_loads_the_shipped_weights():
    net = build_network(family_config("default"), "base")
    state = torch.load(default_weights_dir() / "seed0-base.pt", weights_only=True)
    net.load_state_dict(state)  # strict: same modules, same names
    assert not hasattr(net, "mask_token")


@pytest.mark.parametrize("change, message", [
    ({"queries": "sparse"}, "queries"), ({"proposal_radius": -1}, "proposal_radius"),
    ({"proposal_radius": True}, "proposal_radius"), ({"proposal_radius": 1.5},
                                                      "proposal_radius"),
    ({"position_channels": 1}, "position_channels"), ({"head_levels": 3}, "head_levels"),
    ({"head_levels": True}, "head_levels"),
])
def test_train_config_rejects_bad_architecture_settings(change, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**change)


@pytest.mark.parametrize("change, message", [
    ({"queries": "all"}, "queries"), ({"proposal_radius": -2}, "proposal_radius"),
    ({"position_channels": 1}, "position_channels"),
    ({"proposal_radius": True}, "proposal_radius"), ({"proposal_radius": 1.5},
                                                      "proposal_radius"),
    ({"head_levels": 5}, "head_levels"), ({"head_levels": 3}, "head_levels"),
    ({"head_levels": -1}, "head_levels"), ({"head_levels": True}, "head_levels"),
])
def test_network_rejects_bad_architecture_settings(change, message):
    with pytest.raises(ValueError, match=message):
        _net(**change)


def test_weights_json_without_the_architecture_fields_reads_as_the_dense_network():
    values = family_config("default").as_dict()
    for name in ("queries", "proposal_radius", "position_channels", "head_levels"):
        del values[name]  # a weights.json written before the fields existed
    config = TrainConfig.from_dict(values)
    assert (config.queries, config.proposal_radius, config.position_channels,
            config.head_levels) == ("dense", 1, True, 2)
    assert config.queries in QUERY_MODES


def test_voxels_without_a_proposal_see_the_mask_token_and_the_others_the_image():
    # The head's feature channels: the mask token where no proposal reaches, the sampled image
    # features (those of the dense network with the same weights) where one does.
    net, dense = _net(queries="depth", proposal_radius=1), _net()
    with torch.no_grad():
        net.mask_token.copy_(torch.linspace(-1.0, 1.0, net.mask_token.numel()))
    seen = {}
    for name, model in (("depth", net), ("dense", dense)):
        model.head.register_forward_pre_hook(
            lambda module, args, name=name: seen.__setitem__(name, args[0]))
    inputs = _inputs(5)
    with torch.no_grad():
        net(*inputs)
        dense(*inputs)
    channels = slice(1, 1 + net.mask_token.numel())
    proposed = net.query_mask(inputs[1])[:, 0] == 1  # (B, X, Y, Z): a binary grid's 0 / 1
    assert 0 < int(proposed.sum()) < proposed.numel()
    features = seen["depth"][:, channels].movedim(1, -1)  # (B, X, Y, Z, C)
    image_features = seen["dense"][:, channels].movedim(1, -1)
    assert torch.equal(features[~proposed],
                       net.mask_token.detach().expand(int((~proposed).sum()), -1))
    assert torch.equal(features[proposed], image_features[proposed])
