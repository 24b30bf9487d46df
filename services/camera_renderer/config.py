"""The camera-renderer's config: the camera.* section (rig/config_schema.py holds the docs and ranges;
defaults equal the schema's, a test checks) and the run's seed, and the Renderer built from it."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from protocol.schema_fields import schema_field
from services.camera_renderer.render import Renderer
from services.camera_renderer.texture import Texture, default_texture, load_texture


@dataclass(frozen=True)
class CameraConfig:
    width: int = schema_field("camera", 320)  # (px)
    height: int = schema_field("camera", 240)  # (px)
    fov_deg: float = schema_field("camera", 30.0)  # (deg) horizontal
    rate_hz: float = schema_field("camera", 30.0)  # (Hz) frame rate
    blur_sigma_px: float = schema_field("camera", 1.0, key="blur_sigma")  # (px) Gaussian defocus
    noise_std: float = schema_field("camera", 1.0)  # (grey levels)
    texture: str = schema_field("camera", "")  # image file, tiled; "" = the seeded random board
    texture_scale: float = schema_field("camera", 0.002)  # (m per texture pixel) of a texture file
    seed: int = schema_field("run", 1)  # seeds the random board and the noise

    def deck_texture(self) -> Texture:
        if self.texture:
            return load_texture(Path(self.texture), self.texture_scale)
        return default_texture(self.seed)

    def renderer(self) -> Renderer:
        return Renderer(width=self.width, height=self.height, fov_deg=self.fov_deg, texture=self.deck_texture(),
                        blur_sigma_px=self.blur_sigma_px, noise_std=self.noise_std, seed=self.seed)
