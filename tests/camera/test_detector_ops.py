"""The box head's cheaper operations (detector/model.py: ``max_over``, ``add_upsampled``) give the values of the
operations they replace, bit for bit, and so does the box head built on them (docs/camera.md, "The full detection
off the critical path")."""

from __future__ import annotations

import torch

from ccisac_camera.detector import model as M


def _upsampled(x: torch.Tensor, s: int) -> torch.Tensor:
    """Nearest-neighbour upsampling by ``s``, the box head's former ``_upsample`` (a materialised copy)."""
    b, c, h, w = x.shape
    return x[:, :, :, None, :, None].expand(b, c, h, s, w, s).reshape(b, c, h * s, w * s)


def _reference_dense_box(net: M.RefineNet, maps: list[torch.Tensor]) -> dict:
    """RefineNet.dense_box as it was written with ``amax`` and the upsampled copies."""
    f2, f3, f4, f5 = maps[1:5]
    d = net.lat3(f3) + _upsampled(net.lat4(f4), 2) + _upsampled(net.lat5(f5), 4)
    d = net.fuse(torch.relu(d))
    d = torch.relu(net.lat2(f2) + _upsampled(d, 2))
    mask = net.mask(d)
    m = torch.sigmoid(mask)
    prof_x = torch.cat([d.amax(dim=2), d.mean(dim=2), m.amax(dim=2)], dim=1)
    prof_y = torch.cat([d.amax(dim=3), d.mean(dim=3), m.amax(dim=3)], dim=1)
    logits = torch.cat([net.edge_x(prof_x), net.edge_y(prof_y)], dim=1)
    e = (torch.softmax(logits, dim=2) * net.positions).sum(dim=2)
    box = torch.stack([(e[:, 0] + e[:, 1]) / 2, (e[:, 2] + e[:, 3]) / 2, e[:, 1] - e[:, 0], e[:, 3] - e[:, 2]], 1)
    return {"box": box / M.BOX_UNIT_PX, "edge_logits": logits, "mask_logits": mask[:, 0]}


def test_max_over_is_amax_bit_for_bit():
    g = torch.Generator().manual_seed(0)
    for shape in ((1, 32, 48, 48), (2, 3, 7, 5), (1, 1, 1, 9), (3, 2, 13, 1)):
        x = torch.randn(shape, generator=g)
        x[x < -1.5] = 0.0  # ties, as after a ReLU
        for dim in range(x.dim()):
            assert torch.equal(M.max_over(x, dim), x.amax(dim=dim)), (shape, dim)
    x = torch.randn(1, 4, 6, 6, generator=g)
    x[0, 1, 3, 2] = float("nan")
    assert torch.equal(M.max_over(x, 2).isnan(), x.amax(dim=2).isnan())  # NaN propagates as in amax


def test_add_upsampled_is_the_sum_with_the_upsampled_copy():
    g = torch.Generator().manual_seed(1)
    for s, (h, w) in ((2, (12, 12)), (4, (6, 6)), (2, (24, 24)), (3, (5, 7))):
        b = torch.randn(2, 5, h, w, generator=g)
        a = torch.randn(2, 5, h * s, w * s, generator=g)
        assert torch.equal(M.add_upsampled(a, b, s), a + _upsampled(b, s))


def test_the_box_head_gives_the_values_of_the_amax_and_copy_version():
    torch.manual_seed(2)
    net = M.RefineNet().eval()
    x = torch.rand(5, 3, M.PATCH_PX, M.PATCH_PX)
    with torch.inference_mode():
        _, maps = net.score_and_maps(x)
        got, want = net.dense_box(maps), _reference_dense_box(net, maps)
    for key in want:
        assert torch.equal(got[key], want[key]), key


def test_training_gradients_are_those_of_the_amax_and_copy_version():
    torch.manual_seed(3)
    net = M.RefineNet().train()
    x = torch.rand(3, 3, M.PATCH_PX, M.PATCH_PX)
    grads = []
    for head in (net.dense_box, lambda maps: _reference_dense_box(net, maps)):
        net.zero_grad()
        _, maps = net.score_and_maps(x)
        out = head(maps)
        (out["box"].square().sum() + out["mask_logits"].mean()).backward()
        grads.append([p.grad.clone() for p in net.parameters() if p.grad is not None])
    assert len(grads[0]) == len(grads[1]) > 0
    assert all(torch.equal(a, b) for a, b in zip(*grads))
