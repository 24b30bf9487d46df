"""Synthetic downward camera over the moving textured deck (renders the images the vision uses)."""
