"""Build time against mesh vertex count and lattice size (the thesis's build-time figure).

Warm: every kernel is compiled (or loaded from numba's cache) before the first timing, and each
point is the median of ``--repeat`` builds. ``build_ms`` = voxelise + lattice + attach; file
parsing (``load_ms``) is measured apart, from real files written to a temporary folder.

Two sweeps, both voxelisers:
- ``vertices``: icospheres of growing subdivision (and the bunny, plain and subdivided) at a
  fixed lattice of about 500 particles (resolution 10);
- ``lattice``: one mesh (the bunny when available, else an icosphere) at resolutions 4..64.

Writes ``build_vs_vertices.csv``, ``build_vs_lattice.csv`` and ``build_time.png`` to ``--out``
(default ``bench_out/``) and prints the two targets of issue 2.

    python scripts/bench_build.py [--out bench_out] [--repeat 7] [--quick]
"""

from __future__ import annotations

import argparse
import csv
import statistics
import tempfile
from pathlib import Path

import trimesh

from softbody_server.geometry.body import build_body, warm_up
from softbody_server.geometry.mesh import load_mesh

STAGES = ("load", "voxelize", "lattice", "attach", "build", "total")


SHARED_BUNNY = Path(__file__).resolve().parent.parent.parent / "shared" / "meshes" / "bunny.ply"


def bunny_path() -> Path | None:
    """The bundled bunny, else None."""
    from softbody_server.assets import bundled_meshes

    return bundled_meshes().get("bunny")


def test_meshes(folder: Path, quick: bool) -> list[tuple[str, Path]]:
    """(label, file) for the vertex-count sweep, written as binary PLY files."""
    out = []
    for level in range(1, 6 if quick else 8):
        path = folder / f"icosphere{level}.ply"
        trimesh.creation.icosphere(subdivisions=level).export(path)
        out.append((f"icosphere{level}", path))
    bunny = bunny_path()
    if bunny is not None:
        mesh = load_mesh(bunny)
        vertices, faces = mesh.vertices, mesh.faces
        for level in range(1 if quick else 3):
            path = folder / f"bunny_x{4**level}.ply"
            trimesh.Trimesh(vertices, faces, process=False).export(path)
            out.append((f"bunny_x{4**level}", path))
            vertices, faces = trimesh.remesh.subdivide(vertices, faces)
    if SHARED_BUNNY.is_file():  # the Stanford bunny at 16k faces (third-party, not shipped)
        out.append(("stanford_bunny", SHARED_BUNNY))
    return out


def measure(path: Path, repeat: int, **options) -> dict:
    """Median timings (ms) of ``repeat`` warm builds plus the body's counts."""
    runs = [build_body(path, **options) for _ in range(repeat)]
    body = runs[-1]
    row = {
        "mesh_vertices": len(body.mesh.vertices),
        "mesh_faces": len(body.mesh.faces),
        "particles": body.lattice.particle_count,
        "cells": body.lattice.cell_count,
        "springs": body.lattice.spring_count,
    }
    for stage in STAGES:
        row[f"{stage}_ms"] = statistics.median(run.timings[stage] for run in runs)
    row["build_ms_min"] = min(run.timings["build"] for run in runs)
    return row


def write_csv(path: Path, rows: list[dict]) -> None:
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def plot(out: Path, by_vertices: list[dict], by_lattice: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 4.8))
    for voxelizer, marker in (("raster", "o"), ("raycast", "s")):
        rows = sorted(
            (r for r in by_vertices if r["voxelizer"] == voxelizer),
            key=lambda r: r["mesh_vertices"],
        )
        x = [r["mesh_vertices"] for r in rows]
        left.loglog(x, [r["build_ms"] for r in rows], marker=marker, label=f"build, {voxelizer}")
        if voxelizer == "raster":
            left.loglog(x, [r["load_ms"] for r in rows], "k--", marker=".", label="load (file)")
        rows = [r for r in by_lattice if r["voxelizer"] == voxelizer]
        x = [r["particles"] for r in rows]
        right.loglog(x, [r["build_ms"] for r in rows], marker=marker, label=f"build, {voxelizer}")
        right.loglog(x, [r["lattice_ms"] for r in rows], ":", label=f"lattice stage, {voxelizer}")
    left.axhline(5, color="grey", lw=0.8)
    left.set(
        xlabel="mesh vertices",
        ylabel="time [ms]",
        title="build time vs mesh size (~500 particles, resolution 10)",
    )
    right.axhline(150, color="grey", lw=0.8)
    mesh_name = by_lattice[0]["mesh"]
    right.set(xlabel="particles", ylabel="time [ms]", title=f"build time vs lattice ({mesh_name})")
    for ax in (left, right):
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "build_time.png", dpi=120)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("bench_out"))
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--quick", action="store_true", help="small sweeps (a smoke run)")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    compile_ms = warm_up()
    print(f"compile / cache load: {compile_ms:.0f} ms (excluded from every timing below)")

    with tempfile.TemporaryDirectory() as tmp:
        meshes = test_meshes(Path(tmp), args.quick)
        by_vertices = []
        for label, path in meshes:
            for voxelizer in ("raster", "raycast"):
                row = measure(path, args.repeat, resolution=10, voxelizer=voxelizer)
                by_vertices.append({"mesh": label, "voxelizer": voxelizer, **row})
                print(
                    f"{label:14s} {voxelizer:8s} {row['mesh_vertices']:7d} vertices "
                    f"{row['particles']:6d} particles  load {row['load_ms']:7.2f} ms  "
                    f"build {row['build_ms']:7.2f} ms"
                )
        named = dict(meshes)
        lattice_mesh = next((m for m in meshes if m[0] == "bunny_x1"), meshes[-1])
        big = "bunny_x4" if "bunny_x4" in named else "icosphere6"
        big_mesh = (big, named.get(big, meshes[-1][1]))
        by_lattice = []
        resolutions = (
            (4, 8, 16, 24) if args.quick else (4, 6, 8, 10, 12, 16, 24, 32, 40, 48, 56, 64)
        )
        for resolution in resolutions:
            for voxelizer in ("raster", "raycast"):
                row = measure(
                    lattice_mesh[1], args.repeat, resolution=resolution, voxelizer=voxelizer
                )
                by_lattice.append(
                    {
                        "mesh": lattice_mesh[0],
                        "resolution": resolution,
                        "voxelizer": voxelizer,
                        **row,
                    }
                )
                print(
                    f"{lattice_mesh[0]:14s} {voxelizer:8s} resolution {resolution:3d} "
                    f"{row['particles']:7d} particles {row['springs']:8d} springs  "
                    f"build {row['build_ms']:7.2f} ms"
                )

        # the targets of issue 2
        print("\ntargets (warm, median):")
        small = min(
            (r for r in by_vertices if r["voxelizer"] == "raster"),
            key=lambda r: abs(r["mesh_faces"] - 16_000) + 20 * abs(r["particles"] - 500),
        )
        print(
            f"  ~500 particles from a {small['mesh_faces']}-face mesh ({small['mesh']}): "
            f"{small['particles']} particles, build {small['build_ms']:.2f} ms "
            f"(min {small['build_ms_min']:.2f}; target <= 5), "
            f"load {small['load_ms']:.1f} ms"
        )
        if not args.quick:
            for voxelizer in ("raster", "raycast"):
                resolution = 12
                while True:  # the resolution that first gives >= 50k particles
                    body = build_body(big_mesh[1], resolution=resolution, voxelizer=voxelizer)
                    if body.lattice.particle_count >= 50_000 or resolution > 200:
                        break
                    resolution += 2
                row = measure(big_mesh[1], args.repeat, resolution=resolution, voxelizer=voxelizer)
                print(
                    f"  50k particles from a {row['mesh_faces']}-face mesh ({big_mesh[0]}, "
                    f"{voxelizer}, resolution {resolution}): {row['particles']} particles, "
                    f"build {row['build_ms']:.1f} ms (min {row['build_ms_min']:.1f}; "
                    "target <= 150), "
                    f"load {row['load_ms']:.1f} ms"
                )

    write_csv(args.out / "build_vs_vertices.csv", by_vertices)
    write_csv(args.out / "build_vs_lattice.csv", by_lattice)
    plot(args.out, by_vertices, by_lattice)
    print(f"\nwrote {args.out}/build_vs_vertices.csv, build_vs_lattice.csv, build_time.png")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
