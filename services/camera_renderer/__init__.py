"""Synthetic downward camera over the moving textured deck (renders the images the vision uses)."""

from .render import Renderer
from .texture import Texture, default_texture, load_texture, random_board

__all__ = ["Renderer", "Texture", "default_texture", "load_texture", "random_board"]
