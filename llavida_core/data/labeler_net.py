"""The model-based labeler's network (torch; imported only where a model labeler trains or labels).

One sequence per 1-s interval: a learned class token and the window's seven keyframes, each a token of
:data:`~llavida_core.data.model_labeler.FEATURES` relative to the interval's start; keyframes past the scene's
end are masked out of attention. A few Transformer encoder blocks, then a lateral and a longitudinal head on
the class token (paper appendix A.1: "a few Transformer blocks plus a classification head").
"""

from __future__ import annotations

import torch
from torch import nn


class LabelerNet(nn.Module):
    def __init__(self, n_features: int, n_lateral: int, n_longitudinal: int, *, d_model: int, heads: int,
                 layers: int, ff: int):
        super().__init__()
        self.embed = nn.Linear(n_features, d_model)
        self.cls = nn.Parameter(torch.zeros(1, 1, d_model))
        block = nn.TransformerEncoderLayer(d_model, heads, ff, dropout=0.0, batch_first=True)
        self.encoder = nn.TransformerEncoder(block, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d_model)
        self.lateral = nn.Linear(d_model, n_lateral)
        self.longitudinal = nn.Linear(d_model, n_longitudinal)

    def forward(self, x: torch.Tensor, missing: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``x`` (B, T, F) token features, ``missing`` (B, T) True where a keyframe does not exist; the
        lateral and longitudinal logits (B, classes)."""
        h = torch.cat([self.cls.expand(len(x), -1, -1), self.embed(x)], dim=1)
        pad = torch.cat([torch.zeros(len(x), 1, dtype=torch.bool), missing], dim=1)
        h = self.norm(self.encoder(h, src_key_padding_mask=pad)[:, 0])
        return self.lateral(h), self.longitudinal(h)


def make_net(arch: dict, n_features: int, n_lateral: int, n_longitudinal: int) -> LabelerNet:
    return LabelerNet(n_features, n_lateral, n_longitudinal, d_model=arch["d_model"], heads=arch["heads"],
                      layers=arch["layers"], ff=arch["ff"])


@torch.no_grad()
def predict(net: LabelerNet, x, missing, batch: int = 4096) -> tuple:
    """Argmax class indices (numpy) of every sequence, in batches."""
    net.eval()
    lat, lon = [], []
    for i in range(0, len(x), batch):
        a, b = net(torch.as_tensor(x[i:i + batch]), torch.as_tensor(missing[i:i + batch]))
        lat.append(a.argmax(-1))
        lon.append(b.argmax(-1))
    if not lat:
        return torch.zeros(0, dtype=torch.long).numpy(), torch.zeros(0, dtype=torch.long).numpy()
    return torch.cat(lat).numpy(), torch.cat(lon).numpy()
