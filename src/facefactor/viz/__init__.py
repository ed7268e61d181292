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
from .tsne import tsne, tsne_affinities

__all__ = [
    "tsne",
    "tsne_affinities",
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
