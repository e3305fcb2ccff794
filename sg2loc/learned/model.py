"""The patch network: a small RGB(-D) CNN, input (C, rows s, cols s) -> logits over the
map's objects + "none" on the (rows, cols) patch grid.

One or two stride-2 convolutions reach the skip resolution (input stride 2 or 4), another
halves it, where three 3x3 layers (dilation 1, 2, 4) see the whole input, plus optional global context (the
image's mean feature added everywhere); upsampled and fused with the stride-4 skip, a 1x1
projection to ``emb_dim`` and a cosine classifier whose
class weights are learned per map (SceneGraphLoc's patch-object InfoNCE with learnable object
embeddings). Skip-resolution logits are averaged over each patch (``pool`` cells a side).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn


def _block(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, padding=dilation, dilation=dilation, bias=False),
                         nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class PatchNet(nn.Module):
    def __init__(self, in_channels: int, n_classes: int, width: int = 64, emb_dim: int = 32,
                 pool: int = 1, global_context: bool = True, logit_scale: float = 10.0,
                 stem_stride: int = 4, spatial_context: bool = False):
        super().__init__()
        if stem_stride not in (2, 4):
            raise ValueError(f"stem_stride must be 2 or 4, got {stem_stride}")
        # The skip resolution: stride 2 (one conv) or 4 (two convs) of the input.
        self.stem = (nn.Sequential(_block(in_channels, 32, 2)) if stem_stride == 2 else
                     nn.Sequential(_block(in_channels, 16, 2), _block(16, 32, 2)))
        # Context at stride 8 (a quarter of the positions: the expensive layers run there).
        self.context = nn.Sequential(_block(32, width, 2), _block(width, width),
                                     _block(width, width, dilation=2), _block(width, width, dilation=4))
        self.global_context = global_context
        if global_context:
            self.glob = nn.Conv2d(width, width, 1)
        # Spatial context: the context features pooled on a 4 x 3 grid (the view's layout) and
        # the patch's image coordinates, so the head can say "this view, this image position".
        self.spatial_context = spatial_context
        if spatial_context:
            self.layout = nn.Linear(width * 12, width)
        self.fuse = nn.Sequential(nn.Conv2d(width + 32 + 2 * spatial_context, width, 1, bias=False),
                                  nn.BatchNorm2d(width),
                                  nn.ReLU(inplace=True))
        self.proj = nn.Conv2d(width, emb_dim, 1)
        self.classes = nn.Parameter(torch.randn(n_classes, emb_dim) * 0.1)
        self.pool = int(pool)
        self.logit_scale = float(logit_scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, C, H, W) -> logits (B, n_classes, H / (stem_stride pool), W / (stem_stride pool))."""
        # Channels-last: oneDNN's convolutions (forward and backward) ran 1.2-1.3x faster on
        # this small net than in the default layout (docs/learned-encoder.md, "Time").
        f4 = self.stem(x.contiguous(memory_format=torch.channels_last))
        f = self.context(f4)
        if self.global_context:
            f = F.relu(f + self.glob(f.mean((2, 3), keepdim=True)))
        if self.spatial_context:
            g = F.adaptive_avg_pool2d(f, (3, 4)).flatten(1)
            f = F.relu(f + self.layout(g)[:, :, None, None])
        f = F.interpolate(f, size=f4.shape[2:], mode="nearest")
        parts = [f, f4]
        if self.spatial_context:
            B, _, h, w = f4.shape
            ys = torch.linspace(-1, 1, h, dtype=f4.dtype).view(1, 1, h, 1).expand(B, 1, h, w)
            xs = torch.linspace(-1, 1, w, dtype=f4.dtype).view(1, 1, 1, w).expand(B, 1, h, w)
            parts += [xs, ys]
        f = self.fuse(torch.cat(parts, 1))
        e = F.normalize(self.proj(f), dim=1)
        w = F.normalize(self.classes, dim=1)
        logits = self.logit_scale * torch.einsum("bchw,kc->bkhw", e, w)
        if self.pool > 1:
            logits = F.avg_pool2d(logits, self.pool)
        return logits
