"""A plugin with an encoder of its own: a small residual CNN (docs/extending.md).

Any ``ImageEncoder`` subclass that builds ``self.net`` (float ``[N, C, H, W]`` frames in
``[0, 1]`` to ``[N, embed_dim]``; the base scales the uint8 frames and keeps the leading
dimensions) and lists its constructor arguments in ``config()`` can be pretrained, saved,
loaded and frozen like the built-in ones, once registered:

    vep pretrain --plugin examples/extending/residual_encoder.py method=vep dataset=runs/toy \\
        run_dir=runs/vep_res encoder.class=ResidualEncoder encoder.width=16
"""

from __future__ import annotations

from torch import nn

from vep_torchrl.models import ImageEncoder, register_encoder


class _Block(nn.Module):
    def __init__(self, width: int):
        super().__init__()
        self.body = nn.Sequential(nn.ReLU(), nn.Conv2d(width, width, 3, padding=1), nn.ReLU(),
                                  nn.Conv2d(width, width, 3, padding=1))

    def forward(self, x):
        return x + self.body(x)


@register_encoder
class ResidualEncoder(ImageEncoder):
    """A strided stem, two residual blocks, global average pooling and a linear map.

    Args:
        in_channels, image_size, embed_dim: as every ``ImageEncoder``.
        width: channels of the residual blocks.
    """

    def __init__(self, in_channels: int = 1, image_size: int = 84, embed_dim: int = 64, width: int = 32):
        super().__init__(in_channels, image_size, embed_dim)
        self.width = int(width)
        self.net = nn.Sequential(
            nn.Conv2d(in_channels, width, 5, stride=2, padding=2), _Block(width), _Block(width),
            nn.ReLU(), nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(width, embed_dim),
        )

    def config(self) -> dict:
        # checkpoints rebuild the encoder from these: every constructor argument belongs here
        return {**super().config(), "width": self.width}
