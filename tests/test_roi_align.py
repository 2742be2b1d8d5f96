"""The training RoIAlign (mrgpd.segmentation.roi_align) against torchvision's op: the same
outputs and feature-map gradients on boxes inside, across and beyond the map, tiny and large."""
import torch
from torchvision.ops import MultiScaleRoIAlign, roi_align

from mrgpd.segmentation.roi_align import TrainableMultiScaleRoIAlign, roi_align_trainable


def _rois(n: int, width: float, height: float, gen: torch.Generator) -> torch.Tensor:
    """(n, 5) RoIs in image pixels over a width x height image: random boxes, some crossing or
    beyond the border, some under one feature pixel, batch index 0 or 1."""
    xy = torch.rand(n, 2, generator=gen) * torch.tensor([width * 1.2, height * 1.2]) - 0.1 * torch.tensor([width, height])
    wh = torch.rand(n, 2, generator=gen) * torch.tensor([width, height]) * 0.6 + 0.5
    b = torch.randint(0, 2, (n, 1), generator=gen).float()
    return torch.cat([b, xy, xy + wh], dim=1)


def test_matches_torchvision_forward_and_backward():
    gen = torch.Generator().manual_seed(3)
    for scale, (H, W), out, n in [(0.25, (15, 20), 7, 40), (0.125, (8, 10), 14, 25), (1.0, (5, 6), 7, 9)]:
        feats = torch.randn(2, 8, H, W, generator=gen)
        rois = _rois(n, W / scale, H / scale, gen)
        f1 = feats.clone().requires_grad_(True)
        f2 = feats.clone().requires_grad_(True)
        y1 = roi_align(f1, rois, out, scale, 2)
        y2 = roi_align_trainable(f2, rois, out, scale, 2)
        assert torch.allclose(y1, y2, atol=1e-5), (y1 - y2).abs().max()
        g = torch.randn(y1.shape, generator=gen)
        y1.backward(g)
        y2.backward(g)
        assert torch.allclose(f1.grad, f2.grad, atol=1e-4), (f1.grad - f2.grad).abs().max()
        assert f2.grad.abs().sum() > 0


def test_no_rois_and_no_grad_take_torchvision():
    feats = torch.randn(1, 4, 6, 6, requires_grad=True)
    empty = torch.zeros(0, 5)
    assert roi_align_trainable(feats, empty, 7, 1.0, 2).shape == (0, 4, 7, 7)
    with torch.no_grad():
        rois = torch.tensor([[0.0, 0.5, 0.5, 4.0, 5.0]])
        assert torch.equal(roi_align_trainable(feats, rois, 7, 1.0, 2), roi_align(feats, rois, 7, 1.0, 2))


def test_multiscale_pooler_same_as_torchvision():
    gen = torch.Generator().manual_seed(5)
    names = ["0", "1", "2", "3"]
    x = {k: torch.randn(2, 4, 32 // 2 ** i, 40 // 2 ** i, generator=gen, requires_grad=True) for i, k in enumerate(names)}
    boxes = []
    for _ in range(2):
        xy = torch.rand(12, 2, generator=gen) * torch.tensor([120.0, 90.0])
        wh = torch.rand(12, 2, generator=gen) * 100 + 2
        boxes.append(torch.cat([xy, xy + wh], 1))
    shapes = [(128, 160)] * 2
    ref = MultiScaleRoIAlign(names, 7, 2)
    ours = TrainableMultiScaleRoIAlign(names, 7, 2)
    y1, y2 = ref(x, boxes, shapes), ours(x, boxes, shapes)
    assert torch.allclose(y1, y2, atol=1e-5)
    g = torch.randn(y1.shape, generator=gen)
    grads1 = torch.autograd.grad(y1, list(x.values()), g)
    grads2 = torch.autograd.grad(y2, list(x.values()), g)
    for a, b in zip(grads1, grads2):
        assert torch.allclose(a, b, atol=1e-4)
