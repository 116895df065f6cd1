"""Where the bundled assets (meshes, volume textures, scenes) live, installed or in a checkout."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from softbody_server.errors import UserError

MESH_SUFFIXES = (".obj", ".stl", ".ply", ".off", ".glb", ".gltf")


def asset_dir() -> Path:
    """The ``web_assets`` folder: inside the installed wheel, or at the top of a checkout."""
    installed = Path(str(resources.files("softbody_server"))) / "web_assets"
    if installed.is_dir():
        return installed
    checkout = Path(__file__).resolve().parent.parent / "web_assets"
    if checkout.is_dir():
        return checkout
    raise UserError("bundled assets not found (web_assets/ is missing from the installation)")


def bundled_meshes() -> dict[str, Path]:
    """Bundled mesh name (file stem) -> path."""
    folder = asset_dir() / "meshes"
    return {p.stem: p for p in sorted(folder.iterdir()) if p.suffix.lower() in MESH_SUFFIXES}


def bundled_textures() -> dict[str, Path]:
    """Bundled volume texture name -> ``.npy`` path."""
    folder = asset_dir() / "textures"
    return {p.stem: p for p in sorted(folder.glob("*.npy"))}


def bundled_scenes() -> dict[str, Path]:
    """Bundled example scene name -> ``.toml`` path (shipped inside the package)."""
    folder = Path(__file__).resolve().parent / "scenes"
    return {p.stem: p for p in sorted(folder.glob("*.toml"))}


def is_file(path: str | Path) -> bool:
    """``Path(path).is_file()``, False for a name the OS refuses (too long, a NUL byte)."""
    try:
        return Path(path).is_file()
    except (OSError, ValueError):
        return False


def resolve_mesh(name_or_path: str | Path) -> Path:
    """A path to a mesh file: an existing file, or the name of a bundled mesh."""
    path = Path(name_or_path)
    if is_file(path):
        return path
    meshes = bundled_meshes()
    if str(name_or_path) in meshes:
        return meshes[str(name_or_path)]
    raise UserError(
        f"{name_or_path}: no such file and no bundled mesh of that name "
        f"(bundled: {', '.join(meshes) or 'none'})"
    )
