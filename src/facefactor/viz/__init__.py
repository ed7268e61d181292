"""Visualisation: a headless numpy software renderer, colour maps, grids with titles, PNG output."""

from .render import (
    COLORMAPS,
    PART_PALETTE,
    VIEWS,
    add_colorbar,
    colormap,
    draw_text,
    encode_png,
    part_colors,
    render_grid,
    render_mesh,
    save_png,
    text_size,
    view_rotation,
)

__all__ = [
    "COLORMAPS",
    "PART_PALETTE",
    "VIEWS",
    "add_colorbar",
    "colormap",
    "draw_text",
    "encode_png",
    "part_colors",
    "render_grid",
    "render_mesh",
    "save_png",
    "text_size",
    "view_rotation",
]
