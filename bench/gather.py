"""Benchmark of stage gather: rays/s of `trace_view` and samples/s of the whole stage,
each against open3d's own `cast_rays` throughput on the same rays, as a ratio.

The scene is an icosphere (exact vertex normals) above a context plane, seen by OPENCV
cameras with distortion; the error column is the largest angle between the gathered
shading normals and the analytic sphere's normal at the closed-form ray-sphere hit,
over pixels with n.v >= 0.2 (the default grazing threshold).

`python -m bench.gather [--quick | --size large]` prints the table; `run(quick)` returns
its rows. trace_rays_per_s is per view with the camera's ray grid already built (the
stage builds it once per distinct intrinsics; ray_grid_seconds is that cost). The stage
runs in a child process: stage_peak_rss_mb is its peak resident memory (Linux VmHWM;
`--size large`: one 24 MP view).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fixtures.meshes import icosphere, write_ply
from fixtures.mitsuba_scene import look_at
from core.camera import Camera, save_cameras
from core.files import read_json
from core.raycast import TriMesh, build_scene
from core.stage import StageResult
from stages.gather import Conf as GatherConf, camera_ray_grid, trace_view
from core.linear import LinearImage, write_linear

_CHILD = ("import sys\nfrom stages.gather import main\nrc = main(sys.argv[1:])\n"
          "print(*[line for line in open('/proc/self/status') if line.startswith('VmHWM')])\nsys.exit(rc)")
PLANE = np.array([[-4, -4, -1.2], [4, -4, -1.2], [4, 4, -1.2], [-4, 4, -1.2]], float)
PLANE_FACES = np.array([[0, 1, 2], [0, 2, 3]])


def _camera(eye, width: int, height: int, name: str) -> Camera:
    R, t = look_at(eye, (0.0, 0.0, 0.0))
    focal = 1.6 * width  # the unit sphere at distance 4 fills about 40 % of the width
    return Camera(f"photos/{name}.dng", "OPENCV", width, height,
                  [focal, focal, width / 2 + 3.1, height / 2 - 2.3, -0.08, 0.02, 4e-4, -2e-4],
                  R.tolist(), t.tolist())


def _cameras(width: int, height: int, count: int) -> list[Camera]:
    az = np.linspace(0, 2 * np.pi, count, endpoint=False) + 0.3
    return [_camera((4 * np.cos(a), 4 * np.sin(a), 1.0 + 0.5 * k % 2), width, height, f"v{k}")
            for k, a in enumerate(az)]


def _open3d_rate(scene, camera: Camera, repeats: int = 3) -> float:
    """open3d's cast_rays alone, on the same per-pixel rays (built beforehand), best of `repeats`."""
    import open3d as o3d

    u, v = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
    origin, dirs = camera.pixel_rays(np.stack([u, v], -1).reshape(-1, 2))
    rays = o3d.core.Tensor(np.concatenate([np.broadcast_to(origin, dirs.shape), dirs], -1).astype(np.float32))
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        scene.raycaster.cast_rays(rays)
        best = min(best, time.perf_counter() - t0)
    return len(dirs) / best


def _normal_error_deg(camera: Camera, tr: dict) -> float:
    rows, cols = np.meshgrid(tr["rows"], tr["cols"], indexing="ij")
    origin, dirs = camera.pixel_rays(np.stack([cols + 0.5, rows + 0.5], -1).reshape(-1, 2))
    b = dirs @ origin
    disc = b * b - (origin @ origin - 1.0)
    with np.errstate(invalid="ignore"):
        t = -b - np.sqrt(disc)
    p = (origin + t[:, None] * dirs).reshape(*rows.shape, 3)
    judged = tr["object"] & (np.sum(p * tr["view"], -1) >= 0.2)
    cos = np.clip(np.sum(tr["normal"][judged].astype(np.float64) * p[judged], -1), -1, 1)
    return float(np.degrees(np.arccos(cos)).max())


def _write_capture(root: Path, cameras: list[Camera], mesh) -> tuple[Path, Path]:
    data, out = root / "data", root / "out"
    (data / "photos").mkdir(parents=True)
    (data / "capture.toml").write_text('[object]\nmesh = "object.ply"\ncontext = ["plane.ply"]\n')
    write_ply(data / "object.ply", mesh)
    plane_mesh = type(mesh)(PLANE, PLANE_FACES, np.tile([0.0, 0.0, 1.0], (4, 1)))
    write_ply(data / "plane.ply", plane_mesh)
    rng = np.random.default_rng(0)
    for cam in cameras:
        name = Path(cam.photo).stem
        (data / "photos" / f"{name}.dng").write_bytes(b"")
        rgb = rng.uniform(0.05, 1.0, (cam.height, cam.width, 3)).astype(np.float32)
        write_linear(out / "linear" / f"{name}.exr",
                     LinearImage(rgb, np.ones(rgb.shape[:2], bool), 1e-4 * rgb, {"pipeline:downscale": 1}), "zip")
    save_cameras(out / "cameras.json", cameras)
    return data, out


CONFIGS = {  # name: [(width, height, icosphere subdivisions, views)]
    "quick": [(640, 480, 5, 3)],
    "default": [(640, 480, 5, 3), (2000, 1500, 6, 4)],
    "large": [(6000, 4000, 6, 1)],  # one 24 MP photo: peak memory of a full-size view
}


def run(quick: bool = False, size: str | None = None) -> list[dict]:
    """Rows of the gather benchmark: one per (image size, mesh size); `size` picks CONFIGS."""
    configs = CONFIGS[size or ("quick" if quick else "default")]
    rows = []
    for width, height, subdiv, views in configs:
        mesh = icosphere(1.0, subdiv)
        scene = build_scene(TriMesh(mesh.vertices, mesh.faces, mesh.normals), [TriMesh(PLANE, PLANE_FACES)])
        cameras = _cameras(width, height, views)
        o3d_rate = _open3d_rate(scene, cameras[0])
        t0 = time.perf_counter()
        grid = camera_ray_grid(cameras[0])
        grid_seconds = time.perf_counter() - t0
        t0 = time.perf_counter()
        tr = trace_view(cameras[0], scene, GatherConf(), ray_grid=grid)  # the stage's regime: one grid per camera
        trace_rate = width * height / (time.perf_counter() - t0)
        error = _normal_error_deg(cameras[0], tr)
        del tr, grid
        with tempfile.TemporaryDirectory() as tmp:
            data, out = _write_capture(Path(tmp), cameras, mesh)
            # The stage runs in a child process, so that its peak memory is its own: the child
            # reports its address space's high-water mark (Linux VmHWM; getrusage's maxrss of a
            # child would include the parent's pages at fork time).
            t0 = time.perf_counter()
            child = subprocess.run([sys.executable, "-c", _CHILD, str(data), str(out), "--force"], check=True,
                                   capture_output=True, text=True, cwd=Path(__file__).resolve().parents[1])
            stage_seconds = time.perf_counter() - t0
            peak_kb = int(re.search(r"VmHWM:\s*(\d+)", child.stdout).group(1))
            result = StageResult.from_json(read_json(out / "gather" / "gather.json")["result"])
        gathered = result.counts["candidates"]
        rows.append({
            "bench": "gather", "image": f"{width}x{height}", "faces": len(mesh.faces), "views": views,
            "open3d_rays_per_s": o3d_rate, "trace_rays_per_s": trace_rate, "trace_ratio": trace_rate / o3d_rate,
            "ray_grid_seconds": grid_seconds, "stage_seconds": stage_seconds, "samples_gathered": gathered,
            "samples_kept": result.counts["samples"],
            "samples_per_s": gathered / stage_seconds,
            "stage_rays_per_s": views * width * height / stage_seconds,
            "stage_ratio": views * width * height / stage_seconds / o3d_rate,
            "shadow_rays_per_s": result.metrics["shadow_rays_per_second"],
            "max_normal_error_deg": error,
            "stage_peak_rss_mb": peak_kb / 1024,
        })
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="one small configuration")
    parser.add_argument("--size", choices=sorted(CONFIGS), help="a configuration set (large: one 24 MP view)")
    args = parser.parse_args(argv)
    for row in run(args.quick, args.size):
        print("  ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
