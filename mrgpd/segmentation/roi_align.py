"""RoIAlign for training on a CPU: the same numbers as torchvision's, its backward a sparse product.

torchvision's CPU `roi_align` backward loops over RoIs, channels, bins and samples, recomputing
the bilinear weights per channel; in a Mask R-CNN training step (batch 2, 320x240) it was a
fifth of the step (0.36 s of 1.9 s, torch.profiler on a 1-thread AMD EPYC). RoIAlign is linear
in the feature map: out = S^T F for a sparse S (feature pixels x RoI bins) of bilinear weights,
four per sample point, so the backward is grad_F = S grad_out, one sparse-dense product
(10-13x faster on the same sizes, equal to float rounding: tests/test_roi_align.py).

Only the training path (a feature map that needs a gradient) takes it; inference and export
keep torchvision's op. The rules are torchvision's `aligned=False` ones (Mask R-CNN's): a box
of at least one feature pixel, `sampling_ratio` x `sampling_ratio` samples per bin, a sample
beyond one pixel outside the map counts zero, one within it is clamped to the border.
"""
from __future__ import annotations

import torch
from torchvision.ops import MultiScaleRoIAlign
from torchvision.ops import poolers as tv_poolers


def _axis_samples(start: torch.Tensor, length: torch.Tensor, bins: int, grid: int, size: int):
    """Along one axis of a feature map of `size` pixels, for R RoIs starting at `start` (R,) of
    `length` (R,) feature pixels: the two neighbouring pixel indices (R, bins*grid, 2) of each
    sample point and their bilinear weights (R, bins*grid, 2), zero for a point off the map."""
    k = torch.arange(bins * grid, device=start.device)
    bin_size = (length / bins)[:, None]
    p = start[:, None] + (k // grid)[None] * bin_size + ((k % grid)[None] + 0.5) * bin_size / grid
    on_map = (p >= -1.0) & (p <= size)
    p = p.clamp(min=0.0)
    low = p.floor().long()
    last = low >= size - 1
    low = torch.where(last, torch.full_like(low, size - 1), low)
    high = torch.where(last, low, low + 1)
    frac = torch.where(last, torch.zeros_like(p), p - low.to(p.dtype))
    weights = torch.stack([1.0 - frac, frac], dim=-1) * on_map[..., None]
    return torch.stack([low, high], dim=-1), weights


def bilinear_matrix(rois: torch.Tensor, feature_shape, output_size: tuple[int, int], spatial_scale: float,
                    sampling_ratio: int) -> torch.Tensor:
    """S (B*H*W, R*PH*PW), sparse COO float32: column r*PH*PW + ph*PW + pw holds the weights of
    feature pixel (b, y, x) (row b*H*W + y*W + x) in bin (ph, pw) of RoI r. `rois` (R, 5):
    batch index, x1, y1, x2, y2 in image pixels; `feature_shape` (B, C, H, W)."""
    _, _, H, W = feature_shape
    PH, PW = output_size
    g = int(sampling_ratio)
    R = rois.shape[0]
    rois = rois.float()
    x1, y1, x2, y2 = (rois[:, i] * spatial_scale for i in range(1, 5))
    iy, wy = _axis_samples(y1, (y2 - y1).clamp(min=1.0), PH, g, H)   # (R, PH*g, 2)
    ix, wx = _axis_samples(x1, (x2 - x1).clamp(min=1.0), PW, g, W)   # (R, PW*g, 2)
    b = rois[:, 0].long()
    ny, nx = PH * g * 2, PW * g * 2
    rows = (b[:, None, None] * (H * W) + iy.reshape(R, ny, 1) * W + ix.reshape(R, 1, nx))
    values = wy.reshape(R, ny, 1) * wx.reshape(R, 1, nx) / (g * g)
    dev = rois.device
    cols = (torch.arange(R, device=dev)[:, None, None] * (PH * PW)
            + (torch.arange(ny, device=dev) // (2 * g))[None, :, None] * PW
            + (torch.arange(nx, device=dev) // (2 * g))[None, None, :])
    return torch.sparse_coo_tensor(torch.stack([rows.reshape(-1), cols.reshape(-1)]), values.reshape(-1),
                                   (feature_shape[0] * H * W, R * PH * PW), check_invariants=False)


class _SparseRoIAlign(torch.autograd.Function):
    @staticmethod
    def forward(ctx, features, rois, output_size, spatial_scale, sampling_ratio):
        B, C, H, W = features.shape
        S = bilinear_matrix(rois, features.shape, output_size, spatial_scale, sampling_ratio).coalesce()
        flat = features.float().permute(0, 2, 3, 1).reshape(B * H * W, C)
        out = torch.sparse.mm(S.t(), flat)                         # (R*PH*PW, C)
        ctx.save_for_backward(S)
        ctx.shape, ctx.dtype = (B, C, H, W), features.dtype
        R = rois.shape[0]
        return out.view(R, output_size[0], output_size[1], C).permute(0, 3, 1, 2).to(features.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        (S,) = ctx.saved_tensors
        B, C, H, W = ctx.shape
        G = grad_out.float().permute(0, 2, 3, 1).reshape(-1, C)
        grad = torch.sparse.mm(S, G).view(B, H, W, C).permute(0, 3, 1, 2).to(ctx.dtype)
        return grad, None, None, None, None


def roi_align_trainable(features: torch.Tensor, rois: torch.Tensor, output_size, spatial_scale: float,
                        sampling_ratio: int) -> torch.Tensor:
    """torchvision's `roi_align(features, rois, output_size, spatial_scale, sampling_ratio)`
    (aligned=False, sampling_ratio > 0), via the sparse matrix when a gradient is wanted."""
    size = (output_size, output_size) if isinstance(output_size, int) else tuple(output_size)
    if sampling_ratio <= 0 or not (torch.is_grad_enabled() and features.requires_grad) or rois.numel() == 0:
        return tv_poolers.roi_align(features, rois, output_size=size, spatial_scale=spatial_scale,
                                    sampling_ratio=sampling_ratio)
    return _SparseRoIAlign.apply(features, rois, size, float(spatial_scale), int(sampling_ratio))


class TrainableMultiScaleRoIAlign(MultiScaleRoIAlign):
    """torchvision's `MultiScaleRoIAlign` (the same levels, scales and outputs) whose per-level
    pooling is `roi_align_trainable`."""

    def forward(self, x, boxes, image_shapes):
        feats = tv_poolers._filter_input(x, self.featmap_names)
        if self.scales is None or self.map_levels is None:
            self.scales, self.map_levels = tv_poolers._setup_scales(feats, image_shapes, self.canonical_scale,
                                                                    self.canonical_level)
        rois = tv_poolers._convert_to_roi_format(boxes)
        if len(feats) == 1:
            return roi_align_trainable(feats[0], rois, self.output_size, self.scales[0], self.sampling_ratio)
        levels = self.map_levels(boxes)
        result = torch.zeros((len(rois), feats[0].shape[1]) + tuple(self.output_size), dtype=feats[0].dtype,
                             device=feats[0].device)
        for level, (feature, scale) in enumerate(zip(feats, self.scales)):
            idx = torch.where(levels == level)[0]
            result[idx] = roi_align_trainable(feature, rois[idx], self.output_size, scale,
                                              self.sampling_ratio).to(result.dtype)
        return result


def use_trainable_roi_align(model) -> None:
    """Swap the box and mask RoI poolers of a torchvision Mask R-CNN for the trainable ones
    (the same featmap names, output sizes and sampling ratios; no parameters change)."""
    heads = model.roi_heads
    for name in ("box_roi_pool", "mask_roi_pool"):
        pool = getattr(heads, name, None)
        if pool is not None and type(pool) is MultiScaleRoIAlign:
            new = TrainableMultiScaleRoIAlign(pool.featmap_names, pool.output_size, pool.sampling_ratio,
                                              canonical_scale=pool.canonical_scale,
                                              canonical_level=pool.canonical_level)
            setattr(heads, name, new)


__all__ = ["bilinear_matrix", "roi_align_trainable", "TrainableMultiScaleRoIAlign", "use_trainable_roi_align"]
