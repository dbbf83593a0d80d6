"""Ray-cast renderer: open3d ``RaycastingScene`` + procedural textures + simple shading.

Per frame: one ray per pixel centre (OpenCV pinhole, no distortion) is cast into the
static scene (built once) and into a scene of the agents posed at that time (rebuilt
per frame from their template meshes); the nearer hit wins. Ray directions have unit
camera-z component, so ``t_hit`` *is* the z-depth along the optical axis.

Shading: albedo from :mod:`textures` (anchored to object-local coordinates) times
(sky ambient + Lambert sun with cast shadows), distance haze, sky gradient with
clouds; optional exposure drift, motion blur (average of renders over the shutter)
and Gaussian sensor noise; sRGB gamma, 8-bit.

Outputs per frame (H = height, W = width): ``rgb`` (H, W, 3) uint8; ``depth`` (H, W)
float32 metres, 0 for sky; ``semantic`` (H, W) uint8 class ids; ``instance`` (H, W)
uint16 agent ids, 0 = none.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipelines.sources.base import CLASS_ID
from pipelines.sources.synthetic import textures as tx
from pipelines.sources.synthetic.agents import Traffic, posed_mesh
from pipelines.sources.synthetic.config import WorldConfig
from pipelines.sources.synthetic.ego import EgoTrack
from pipelines.sources.synthetic.scene import StaticWorld

SKY = CLASS_ID["sky"]
AGENT_RANGE_M = 160.0  # agents farther than this from the camera are not posed


@dataclass
class RenderedFrame:
    rgb: np.ndarray
    depth: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    visible_px: np.ndarray  # (n_agents + 1,) pixel count per instance id


@dataclass
class _Cast:
    """Nearest hits of one camera pose; (N,) or (N, k) arrays over all pixels."""

    origin: np.ndarray  # (3,)
    dirs: np.ndarray  # (N, 3) world directions, camera-z component 1
    t: np.ndarray  # (N,) z-depth, inf = sky
    normal: np.ndarray  # (N, 3) world normals facing the camera
    dyn: np.ndarray  # (N,) bool: the hit is an agent
    prim: np.ndarray  # (N,) triangle index in its scene
    bary: np.ndarray  # (N, 2)
    dyn_agent: np.ndarray  # per dynamic triangle: agent index
    dyn_mat: np.ndarray
    dyn_cls: np.ndarray
    states: object
    dyn_scene: object | None


class Renderer:
    """Renders frames of one world. ``threads``: open3d threads (1 = deterministic and
    what one worker process of a pool should use)."""

    def __init__(self, cfg: WorldConfig, static: StaticWorld, traffic: Traffic, ego: EgoTrack,
                 threads: int = 1):
        import open3d as o3d

        self.o3d = o3d
        self.cfg, self.static, self.traffic, self.ego = cfg, static, traffic, ego
        self.threads = int(threads)
        self.scene = o3d.t.geometry.RaycastingScene(nthreads=self.threads)
        self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(static.vertices)),
                                 o3d.core.Tensor(np.ascontiguousarray(static.faces)))
        W, H = cfg.width, cfg.height
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        self.dirs_cam = np.stack([(u - cfg.principal_x) / cfg.focal_x,
                                  (v - cfg.principal_y) / cfg.focal_y,
                                  np.ones_like(u)], -1).reshape(-1, 3)
        self.dir_len = np.linalg.norm(self.dirs_cam, axis=1)
        az, el = math.radians(cfg.sun_azimuth_deg), math.radians(cfg.sun_elevation_deg)
        self.sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        # agent template data, concatenated once per frame
        self._tpl_cache: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        rng = np.random.default_rng([cfg.seed, 0xE7])
        self._exp_phase = rng.uniform(0, 2 * math.pi, 2)
        n_steps = int(cfg.duration_s / 6.0) + 2
        self._exp_steps = (np.cumsum(rng.uniform(4.0, 12.0, n_steps)), rng.normal(0, 0.25, n_steps))

    # --- geometry -----------------------------------------------------------------
    def _agent_mesh(self, t_ns: int, cam: np.ndarray):
        """Posed agents near the camera as one mesh: vertices, faces, per-triangle agent
        index, material and class."""
        st = self.traffic.states_at(t_ns)
        verts, faces, agent_idx, mats, clss = [], [], [], [], []
        nv = 0
        for i, ag in enumerate(self.traffic.agents):
            if not st.active[i]:
                continue
            if (st.x[i] - cam[0]) ** 2 + (st.y[i] - cam[1]) ** 2 > AGENT_RANGE_M ** 2:
                continue
            m = ag.template.mesh
            verts.append(posed_mesh(ag, st.x[i], st.y[i], st.yaw[i], st.phase[i]))
            faces.append(m.faces + nv)
            agent_idx.append(np.full(m.n_tris, i, np.int32))
            mats.append(m.material)
            clss.append(m.klass)
            nv += m.vertices.shape[0]
        if not verts:
            return st, None
        return st, (np.concatenate(verts).astype(np.float32), np.concatenate(faces).astype(np.uint32),
                    np.concatenate(agent_idx), np.concatenate(mats), np.concatenate(clss))

    def _cast(self, t_ns: int) -> _Cast:
        o3d = self.o3d
        pose = self.ego.camera_poses(np.array([t_ns], dtype=np.int64))[0]
        R, c = pose[:, :3], pose[:, 3]
        dirs = self.dirs_cam @ R.T
        rays = np.empty((dirs.shape[0], 6), np.float32)
        rays[:, :3] = c
        rays[:, 3:] = dirs
        rt = o3d.core.Tensor(rays)
        r = self.scene.cast_rays(rt, nthreads=self.threads)
        t = r["t_hit"].numpy().astype(np.float64)
        prim = r["primitive_ids"].numpy().astype(np.int64)
        bary = r["primitive_uvs"].numpy()
        normal = r["primitive_normals"].numpy().astype(np.float64)
        dyn = np.zeros(t.shape, bool)
        st, mesh = self._agent_mesh(t_ns, c)
        dyn_scene = None
        empty = np.zeros(0, np.int32)
        dyn_agent, dyn_mat, dyn_cls = empty, empty.astype(np.uint8), empty.astype(np.uint8)
        if mesh is not None:
            v, f, dyn_agent, dyn_mat, dyn_cls = mesh
            dyn_scene = o3d.t.geometry.RaycastingScene(nthreads=self.threads)
            dyn_scene.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(f))
            rd = dyn_scene.cast_rays(rt, nthreads=self.threads)
            td = rd["t_hit"].numpy().astype(np.float64)
            dyn = td < t
            if dyn.any():
                t = np.where(dyn, td, t)
                prim = np.where(dyn, rd["primitive_ids"].numpy().astype(np.int64), prim)
                bary = np.where(dyn[:, None], rd["primitive_uvs"].numpy(), bary)
                normal = np.where(dyn[:, None], rd["primitive_normals"].numpy().astype(np.float64), normal)
        flip = np.einsum("ij,ij->i", normal, dirs) > 0
        normal[flip] *= -1.0
        return _Cast(c, dirs, t, normal, dyn, prim, bary, dyn_agent, dyn_mat, dyn_cls, st, dyn_scene)

    def cast_only(self, t_ns: int) -> np.ndarray:
        """Bare ray casting of one frame (static + agents), for benchmarks: z-depth (N,)."""
        return self._cast(t_ns).t

    # --- labels ---------------------------------------------------------------------
    def _labels(self, cst: _Cast) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        hit = np.isfinite(cst.t)
        sem = np.full(cst.t.shape, SKY, np.uint8)
        inst = np.zeros(cst.t.shape, np.uint16)
        s_hit = hit & ~cst.dyn
        sem[s_hit] = self.static.klass[cst.prim[s_hit]]
        if cst.dyn.any():
            tri = cst.prim[cst.dyn]
            sem[cst.dyn] = cst.dyn_cls[tri]
            ids = np.array([a.id for a in self.traffic.agents], np.uint16)
            inst[cst.dyn] = ids[cst.dyn_agent[tri]]
        depth = np.where(hit, cst.t, 0.0).astype(np.float32)
        return depth, sem, inst

    # --- appearance -------------------------------------------------------------------
    def _albedo(self, cst: _Cast, hit: np.ndarray) -> np.ndarray:
        st = self.static
        idx = np.flatnonzero(hit)
        n = idx.size
        p = cst.origin + cst.dirs[idx] * cst.t[idx, None]
        nrm = cst.normal[idx]
        dyn = cst.dyn[idx]
        prim = cst.prim[idx]
        mat = np.empty(n, np.uint8)
        origin = np.zeros((n, 3))
        yaw = np.zeros(n)
        colour = np.zeros((n, 3), np.float32)
        colour2 = np.zeros((n, 3), np.float32)
        seed = np.zeros(n, np.int64)
        uv = np.zeros((n, 4), np.float32)
        s_ = ~dyn
        if s_.any():
            tri = prim[s_]
            ob = st.obj[tri]
            mat[s_] = st.material[tri]
            origin[s_], yaw[s_] = st.origin[ob], st.yaw[ob]
            colour[s_], colour2[s_], seed[s_] = st.colour[ob], st.colour2[ob], st.seed[ob]
            fv = st.faces[tri].astype(np.int64)
            b = cst.bary[idx[s_]]
            w0 = (1.0 - b[:, 0] - b[:, 1])[:, None]
            uv[s_] = st.uv[fv[:, 0]] * w0 + st.uv[fv[:, 1]] * b[:, :1] + st.uv[fv[:, 2]] * b[:, 1:2]
        if dyn.any():
            tri = prim[dyn]
            ai = cst.dyn_agent[tri]
            mat[dyn] = cst.dyn_mat[tri]
            sts = cst.states
            origin[dyn, 0], origin[dyn, 1], yaw[dyn] = sts.x[ai], sts.y[ai], sts.yaw[ai]
            ags = self.traffic.agents
            colour[dyn] = np.stack([ags[i].colour for i in range(len(ags))])[ai]
            colour2[dyn] = np.stack([ags[i].colour2 for i in range(len(ags))])[ai]
            seed[dyn] = np.array([a.seed for a in ags], np.int64)[ai]
        c, s = np.cos(yaw), np.sin(yaw)
        rel = p - origin
        pl = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1], rel[:, 2]], 1)
        nl = np.stack([c * nrm[:, 0] + s * nrm[:, 1], -s * nrm[:, 0] + c * nrm[:, 1], nrm[:, 2]], 1)
        dl = self.dir_len[idx]
        cos_inc = np.abs(np.einsum("ij,ij->i", nrm, cst.dirs[idx])) / dl
        fp = (cst.t[idx] / self.cfg.focal_x / np.maximum(cos_inc, 0.12)).astype(np.float32)
        albedo = np.zeros((n, 3), np.float32)
        for m in np.unique(mat):
            sel = np.flatnonzero(mat == m)
            h = tx.Hits(pl=pl[sel], nl=nl[sel], uv=uv[sel], colour=colour[sel], colour2=colour2[sel],
                        seed=seed[sel], fp=fp[sel], pothole_density=self.cfg.pothole_density)
            albedo[sel] = tx.SHADERS[tx.M(int(m))](h)
        return albedo

    def _radiance(self, cst: _Cast) -> np.ndarray:
        """Linear radiance (N, 3) of one cast (before exposure and gamma)."""
        cfg = self.cfg
        hit = np.isfinite(cst.t)
        out = np.empty((cst.t.shape[0], 3), np.float32)
        dl = self.dir_len
        unit = cst.dirs / dl[:, None]
        out[~hit] = tx.sky(unit[~hit], 1.0 / cfg.focal_x)
        if not hit.any():
            return out
        idx = np.flatnonzero(hit)
        albedo = self._albedo(cst, hit)
        nrm = cst.normal[idx]
        ndl = np.clip(nrm @ self.sun, 0.0, None)
        lit = ndl
        if cfg.shadows:
            cand = ndl > 0
            if cand.any():
                ci = idx[cand]
                p = cst.origin + cst.dirs[ci] * cst.t[ci, None] + cst.normal[ci] * 0.03
                rays = np.empty((ci.size, 6), np.float32)
                rays[:, :3] = p
                rays[:, 3:] = self.sun
                rt = self.o3d.core.Tensor(rays)
                occ = self.scene.test_occlusions(rt, nthreads=self.threads).numpy()
                if cst.dyn_scene is not None:
                    occ |= cst.dyn_scene.test_occlusions(rt, nthreads=self.threads).numpy()
                lit = ndl.copy()
                lit[np.flatnonzero(cand)[occ]] = 0.0
        ambient = (0.30 + 0.12 * np.clip(nrm[:, 2], -1, 1))[:, None] * np.array([0.85, 0.92, 1.0], np.float32)
        sun = lit[:, None] * np.array([1.0, 0.95, 0.88], np.float32) * 0.95
        col = albedo * (ambient + sun)
        dist = cst.t[idx] * dl[idx]
        fog = (1.0 - np.exp(-dist / cfg.haze_m)).astype(np.float32)[:, None]
        col = col * (1 - fog) + tx.srgb((200, 205, 210)) * 0.9 * fog
        out[idx] = col
        return out

    def exposure(self, t_ns: int) -> float:
        """Exposure gain at time t (1 unless exposure_change): slow drift plus steps."""
        if not self.cfg.exposure_change:
            return 1.0
        t = (t_ns - self.ego.t0_ns) * 1e-9
        g = 0.18 * math.sin(2 * math.pi * t / 23.0 + self._exp_phase[0])
        g += 0.08 * math.sin(2 * math.pi * t / 7.3 + self._exp_phase[1])
        at, size = self._exp_steps
        g += float(np.sum(size * 0.5 * (1 + np.tanh((t - at) / 0.3))))
        return math.exp(g)

    def render(self, frame_index: int, t_ns: int) -> RenderedFrame:
        """Render one frame at time ``t_ns`` (labels at exactly t; colour over the shutter
        when motion blur is on)."""
        cfg = self.cfg
        cst = self._cast(t_ns)
        depth, sem, inst = self._labels(cst)
        if cfg.motion_blur:
            acc = np.zeros((cst.t.shape[0], 3), np.float32)
            k = cfg.motion_blur_samples
            for j in range(k):
                tj = int(t_ns + round((j / (k - 1) - 0.5) * cfg.shutter_s * 1e9))
                cj = cst if tj == t_ns else self._cast(tj)
                acc += self._radiance(cj) * self.exposure(tj)
            rad = acc / k
        else:
            rad = self._radiance(cst) * self.exposure(t_ns)
        img = np.clip(rad * 1.15, 0.0, 1.0) ** (1 / 2.2) * 255.0
        if cfg.image_noise and cfg.image_noise_std > 0:
            rng = np.random.default_rng([cfg.seed, 0x1A6E, frame_index])
            img = img + rng.normal(0.0, cfg.image_noise_std, img.shape).astype(np.float32)
        H, W = cfg.height, cfg.width
        rgb = np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(H, W, 3)
        visible = np.bincount(inst, minlength=len(self.traffic) + 1)
        return RenderedFrame(rgb, depth.reshape(H, W), sem.reshape(H, W), inst.reshape(H, W), visible)
