"""The learned detector's network: a small U-Net in plain torch (no torchvision), and its input encoding.

Four input channels: RGB normalised by the checkpoint's mean and std, and depth clipped to
``max_depth`` and scaled to 0..1 (0 where there is no reading). Three 2x poolings and three
upsamplings with skip connections; a 1x1 head gives one logit per category (index 0: background).
Kept apart from ``learned.py`` so the settings check runs without importing torch.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import torch
from torch import nn

if TYPE_CHECKING:
    from agentvln.services.perception.learned import CheckpointConfig

IN_CHANNELS = 4


def _block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True),
                         nn.Conv2d(cout, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class SegNet(nn.Module):
    """U-Net-lite: widths w, 2w, 4w, 4w (bottleneck at 1/8 size), decoder back to full input size."""

    def __init__(self, classes: int, width: int = 16) -> None:
        super().__init__()
        w = width
        self.enc1, self.enc2, self.enc3 = _block(IN_CHANNELS, w), _block(w, 2 * w), _block(2 * w, 4 * w)
        self.mid = _block(4 * w, 4 * w)
        self.dec3, self.dec2, self.dec1 = _block(8 * w, 2 * w), _block(4 * w, w), _block(2 * w, w)
        self.head = nn.Conv2d(w, classes, 1)
        self.pool = nn.MaxPool2d(2)
        self.up = nn.Upsample(scale_factor=2, mode="bilinear", align_corners=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        e1 = self.enc1(x)
        e2 = self.enc2(self.pool(e1))
        e3 = self.enc3(self.pool(e2))
        m = self.mid(self.pool(e3))
        d3 = self.dec3(torch.cat([self.up(m), e3], dim=1))
        d2 = self.dec2(torch.cat([self.up(d3), e2], dim=1))
        d1 = self.dec1(torch.cat([self.up(d2), e1], dim=1))
        return self.head(d1)  # type: ignore[no-any-return]


def encode(rgb: np.ndarray, depth: np.ndarray, config: CheckpointConfig) -> np.ndarray:
    """A frame as the network's input: 4 x input_height x input_width float32."""
    size = (config.input_width, config.input_height)
    small = cv2.resize(np.ascontiguousarray(rgb, np.uint8), size, interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    small = (small - np.asarray(config.mean, np.float32)) / np.asarray(config.std, np.float32)
    d = cv2.resize(np.nan_to_num(np.asarray(depth, np.float32), nan=0.0, posinf=0.0, neginf=0.0), size,
                   interpolation=cv2.INTER_NEAREST)
    d = np.clip(np.where(d > 0, d, 0.0), 0.0, config.max_depth) / config.max_depth
    return np.concatenate([small.transpose(2, 0, 1), d[None]], axis=0).astype(np.float32)


def build(config: CheckpointConfig) -> SegNet:
    return SegNet(len(config.categories), config.width)


def load_model(path: Path, config: CheckpointConfig) -> SegNet:
    """The network with the weights at ``path`` (a state dict: nothing but tensors is unpickled), in eval mode."""
    model = build(config)
    model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
    return model.eval()


def save_model(path: Path, model: SegNet) -> None:
    torch.save(model.state_dict(), path)
