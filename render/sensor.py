"""The sensor: exposure, shot and read noise, saturation, quantisation to 8 or 16 bits.

Signals are in *full-scale units* (1.0 = saturation).  With ``full_well``
electrons at full scale, shot noise has standard deviation
``sqrt(signal / full_well)`` (Gaussian approximation of Poisson, exact enough
above a few electrons and much faster), read noise ``read_noise_dn / 255``
(given in 8-bit DN whatever the output depth).  Then clip to [0, 1] and
quantise: ``round(x * (2**bits - 1))``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Sensor:
    exposure: float = 1.0  # multiplies every light source (body, emitters, stars, Earth)
    read_noise_dn: float = 0.5  # read noise, 8-bit DN; 0 with full_well 0 = noiseless
    full_well: float = 4000.0  # electrons at full scale; 0 disables shot noise
    bit_depth: int = 8

    def __post_init__(self):
        if self.bit_depth not in (8, 16):
            raise ValueError(f"bit depth must be 8 or 16, got {self.bit_depth}")
        if self.exposure < 0 or self.read_noise_dn < 0 or self.full_well < 0:
            raise ValueError("exposure, noise and full well must be >= 0")

    @property
    def noiseless(self) -> bool:
        return self.read_noise_dn == 0 and self.full_well == 0

    @property
    def max_value(self) -> int:
        return (1 << self.bit_depth) - 1

    def capture(self, signal: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Signal (already multiplied by the exposure) -> uint8 / uint16 image, same shape."""
        x = np.array(signal, dtype=np.float32)  # a copy: the caller's signal stays untouched
        if not self.noiseless:
            r2 = np.float32((self.read_noise_dn / 255.0) ** 2)
            noise = rng.standard_normal(x.shape, dtype=np.float32)
            if self.full_well > 0:
                sd = np.maximum(x, 0)
                sd *= np.float32(1.0 / self.full_well)
                sd += r2
                np.sqrt(sd, out=sd)
                noise *= sd
            else:
                noise *= np.sqrt(r2)
            x += noise
        top = np.float32(self.max_value)
        x *= top
        x += np.float32(0.5)
        np.clip(x, 0.0, top + np.float32(0.25), out=x)
        return x.astype(np.uint8 if self.bit_depth == 8 else np.uint16)
