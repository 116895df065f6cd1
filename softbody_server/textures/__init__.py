"""Volume textures: procedural ones the product generates, loaded ``.npy`` volumes, sampling."""

from softbody_server.textures.procedural import (
    TEXTURE_NAMES,
    load_texture,
    load_volume,
    make_texture,
    sample_trilinear,
)

__all__ = ["TEXTURE_NAMES", "load_texture", "load_volume", "make_texture", "sample_trilinear"]
