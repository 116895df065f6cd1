"""``softbody build MESH``: build a soft body from a mesh and print its figures."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from softbody_server.commands import add_size_options
from softbody_server.errors import UserError


def register(sub) -> None:
    p = sub.add_parser(
        "build",
        help="build a soft body from a mesh and print its counts and stage timings",
        description=(
            "Load MESH (a file or a bundled mesh name), voxelise it, build the particle lattice "
            "and attach the mesh. Prints particle, cell, spring and vertex counts and the time "
            "of each stage; JIT compilation is excluded and reported apart."
        ),
    )
    p.add_argument("mesh", metavar="MESH", help="mesh file (OBJ, STL, PLY, OFF, GLB/glTF) or name")
    add_size_options(p)
    p.add_argument("--voxelizer", choices=("raster", "raycast"), default="raster")
    p.add_argument("--neighbours", type=int, choices=(6, 18, 26), default=26)
    p.add_argument("--embedding", choices=("trilinear", "corner"), default="trilinear")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--save", metavar="BODY.npz", help="write the body's arrays to an .npz file")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from softbody_server.geometry.body import body_options, build_body

    body = build_body(args.mesh, **body_options(args))
    if args.save:
        save_body(body, Path(args.save))
    figures = body.summary()
    if args.json:
        print(json.dumps(figures))
    else:
        print(format_figures(figures))
    return 0


def format_figures(f: dict) -> str:
    lines = [
        f"mesh        {f['mesh']} ({f['vertices']} vertices, {f['faces']} faces)",
        f"lattice     grid size {f['grid_size']:.4g}, {f['voxelizer']}, "
        f"{f['neighbours']} neighbours, {f['embedding']} embedding",
        f"particles   {f['particles']}",
        f"cells       {f['cells']}",
        f"springs     {f['springs']}",
        f"vertices    {f['vertices']}",
        f"load        {f['load_ms']:8.2f} ms",
        f"voxelize    {f['voxelize_ms']:8.2f} ms",
        f"lattice     {f['lattice_ms']:8.2f} ms",
        f"attach      {f['attach_ms']:8.2f} ms",
        f"build       {f['build_ms']:8.2f} ms  (voxelize + lattice + attach)",
        f"total       {f['total_ms']:8.2f} ms",
        f"compile     {f['compile_ms']:8.2f} ms  (JIT / cache load, excluded above)",
    ]
    return "\n".join(lines)


def save_body(body, path: Path) -> None:
    """Write the body's arrays (all in the normalised frame) to ``path`` (.npz)."""
    import numpy as np

    if path.suffix.lower() != ".npz":
        raise UserError(f"{path}: --save needs a .npz file name")
    lat, emb, mesh = body.lattice, body.attachment, body.mesh
    try:
        np.savez(
            path,
            particles=lat.particle_pos,
            particle_grid=lat.particle_grid,
            cells=lat.cells,
            springs=lat.springs,
            rest_length=lat.rest_length,
            stiffness_scale=lat.stiffness_scale,
            cell_centres=lat.cell_centres,
            vertices=mesh.vertices,
            normals=mesh.normals,
            faces=mesh.faces,
            vertex_cell=emb.vertex_cell,
            vertex_coords=emb.coords,
            cell_size=lat.cell_size,
            origin=lat.origin,
            scale=mesh.scale,
            offset=mesh.offset,
            neighbours=lat.neighbours,
            embedding=emb.mode,
        )
    except OSError as exc:
        raise UserError(f"{path}: cannot write ({exc.strerror or exc})") from None
