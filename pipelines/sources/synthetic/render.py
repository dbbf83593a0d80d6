"""Ray-cast renderer: open3d ``RaycastingScene`` + procedural textures + simple shading.

Per frame: one ray per pixel centre (OpenCV pinhole, no distortion) is cast into the
static scene (built once) and into a scene of the agents posed at that time (rebuilt
per frame from their template meshes); the nearer hit wins. Ray directions have unit
camera-z component, so ``t_hit`` *is* the z-depth along the optical axis.

Shading: albedo from :mod:`textures` (anchored to object-local coordinates) times
(sky ambient + Lambert sun with cast shadows), distance haze, sky gradient with
clouds; optional exposure drift, motion blur (average of renders over the shutter)
and Gaussian sensor noise; a gamma-2 camera curve, 8-bit.

Outputs per frame (H = height, W = width): ``rgb`` (H, W, 3) uint8; ``depth`` (H, W)
float32 metres, 0 for sky; ``semantic`` (H, W) uint8 class ids; ``instance`` (H, W)
uint16 agent ids, 0 = none.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

import pipelines.sources.synthetic.textures as tx
from pipelines.contracts.classes import CLASS_ID
from pipelines.sources.synthetic.agents import Traffic, posed_mesh
from pipelines.sources.synthetic.config import WorldConfig
from pipelines.sources.synthetic.ego import EgoTrack
from pipelines.sources.synthetic.scene import StaticWorld

SKY = CLASS_ID["sky"]
AGENT_RANGE_M = 160.0  # agents farther than this from the camera are not posed
SHADOW_RANGE_M = 100.0  # z-depth beyond which surfaces are not tested for cast shadows
_STRIP_MAX = int(tx.M.KERB)  # strip materials (road coordinates) have the lowest ids


_MALLOC_TUNED = False


def _keep_freed_memory() -> None:
    """Ask glibc to keep freed memory for reuse instead of returning it to the kernel.

    Every frame allocates and frees a few hundred temporary arrays of 0.1-2 MB; with
    glibc's default trimming each of them is faulted in again page by page, which
    costs about 15 % of the render time in system time. After this call the process
    keeps up to 128 MB of freed heap (arrays up to 32 MB come from the heap). No-op
    where glibc's ``mallopt`` is not available."""
    global _MALLOC_TUNED
    if _MALLOC_TUNED:
        return
    _MALLOC_TUNED = True
    try:
        import ctypes
        import ctypes.util

        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        m_trim_threshold, m_mmap_threshold = -1, -3
        libc.mallopt(m_mmap_threshold, 32 * 1024 * 1024)
        libc.mallopt(m_trim_threshold, 128 * 1024 * 1024)
    except (OSError, AttributeError):  # not glibc: nothing to tune
        pass


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise dot product of two (N, 3) arrays (no BLAS, no einsum dispatch)."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


@dataclass
class RenderedFrame:
    rgb: np.ndarray
    depth: np.ndarray
    semantic: np.ndarray
    instance: np.ndarray
    visible_px: np.ndarray  # (n_agents + 1,) pixel count per instance id


@dataclass
class _Cast:
    """Nearest hits of one camera pose over all N pixels."""

    origin: np.ndarray  # (3,) camera centre
    dirs: np.ndarray  # (N, 3) float32 world directions, camera-z component 1
    t: np.ndarray  # (N,) float32 z-depth, inf = sky
    normal: np.ndarray  # (N, 3) float32 world normals facing the camera
    dyn: np.ndarray  # (N,) bool: the hit is an agent
    prim: np.ndarray  # (N,) int64 triangle index in its scene
    bary: np.ndarray  # (N, 2) float32 barycentric coordinates
    agents: _Posed | None


@dataclass
class _Posed:
    """Agents posed for one frame, as one mesh, with its raycasting scene."""

    scene: object
    tri_agent: np.ndarray  # per triangle: agent index
    tri_mat: np.ndarray
    tri_cls: np.ndarray
    x: np.ndarray  # (A,) poses of all agents at this time
    y: np.ndarray
    yaw: np.ndarray
    primary: np.ndarray  # (N,) bool: pixels whose rays may hit an agent
    shadow: np.ndarray  # (N,) bool: pixels an agent's shadow may fall on


class Renderer:
    """Renders frames of one world. ``threads``: open3d threads (1 = one core, what a
    worker process of a pool should use)."""

    def __init__(self, cfg: WorldConfig, static: StaticWorld, traffic: Traffic, ego: EgoTrack,
                 threads: int = 1):
        import open3d as o3d

        _keep_freed_memory()
        self.o3d = o3d
        self.cfg, self.static, self.traffic, self.ego = cfg, static, traffic, ego
        self.threads = int(threads)
        self.scene = o3d.t.geometry.RaycastingScene(nthreads=self.threads)
        self.scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(static.vertices)),
                                 o3d.core.Tensor(np.ascontiguousarray(static.faces)))
        W, H = cfg.width, cfg.height
        self.K = np.array([[cfg.focal_x, 0, cfg.principal_x], [0, cfg.focal_y, cfg.principal_y],
                           [0, 0, 1.0]])
        u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
        self.dirs_cam = np.stack([(u - cfg.principal_x) / cfg.focal_x,
                                  (v - cfg.principal_y) / cfg.focal_y,
                                  np.ones_like(u)], -1).reshape(-1, 3).astype(np.float32)
        self.dir_len = np.linalg.norm(self.dirs_cam, axis=1).astype(np.float32)
        self._haze = tx.srgb((200, 205, 210)) * np.float32(0.9)
        az, el = math.radians(cfg.sun_azimuth_deg), math.radians(cfg.sun_elevation_deg)
        self.sun = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        # per-triangle and per-object tables of the static scene
        st = static
        self.tri_uv = st.uv[st.faces.astype(np.int64)]  # (F, 3, 4)
        # per triangle: object frame (x, y, z, cos yaw, sin yaw) and colours, seed
        ob = st.obj
        self.tri_frame = np.concatenate([st.origin[ob], np.cos(st.yaw)[ob, None], np.sin(st.yaw)[ob, None]],
                                        1).astype(np.float32)
        self.tri_colours = np.concatenate([st.colour[ob], st.colour2[ob]], 1).astype(np.float32)
        self.tri_seed = st.seed[ob]
        ags = traffic.agents
        self.ag_colour = np.stack([a.colour for a in ags]).astype(np.float32) if ags else None
        self.ag_colour2 = np.stack([a.colour2 for a in ags]).astype(np.float32) if ags else None
        self.ag_seed = np.array([a.seed for a in ags], np.int64)
        self.ag_ids = np.array([a.id for a in ags], np.uint16)
        self.ag_lo = np.stack([a.template.mesh.bounds()[0] for a in ags]) - 0.3 if ags else None
        self.ag_hi = np.stack([a.template.mesh.bounds()[1] for a in ags]) + 0.3 if ags else None
        rng = np.random.default_rng([cfg.seed, 0xE7])
        self._exp_phase = rng.uniform(0, 2 * math.pi, 2)
        n_steps = int(cfg.duration_s / 6.0) + 2
        self._exp_steps = (np.cumsum(rng.uniform(4.0, 12.0, n_steps)), rng.normal(0, 0.25, n_steps))

    # --- geometry -----------------------------------------------------------------
    def _rect_mask(self, pts_world: np.ndarray, R: np.ndarray, c: np.ndarray,
                   mask: np.ndarray) -> bool:
        """Mark in ``mask`` (H, W) the image rectangle that bounds the projection of the
        convex hull of ``pts_world`` (P, 3), clipped at the near plane (every segment
        between two points that crosses it contributes its crossing). Returns False
        when nothing of the hull is in front of the camera or inside the image."""
        near = 0.05
        pc = (pts_world - c) @ R
        front = pc[:, 2] >= near
        if not front.any():
            return False
        pts = pc[front]
        if not front.all():
            i, j = np.triu_indices(pc.shape[0], 1)
            cross = front[i] != front[j]
            a, b = pc[i[cross]], pc[j[cross]]
            f = (near - a[:, 2]) / (b[:, 2] - a[:, 2])
            pts = np.concatenate([pts, a + (b - a) * f[:, None]])
        H, W = mask.shape
        uv = pts[:, :2] / pts[:, 2:3] * [self.K[0, 0], self.K[1, 1]] + [self.K[0, 2], self.K[1, 2]]
        u0, v0 = np.floor(uv.min(0)).astype(int) - 1
        u1, v1 = np.ceil(uv.max(0)).astype(int) + 2
        if u1 < 0 or v1 < 0 or u0 >= W or v0 >= H:
            return False
        mask[max(v0, 0):min(v1, H), max(u0, 0):min(u1, W)] = True
        return True

    def _pose_agents(self, t_ns: int, R: np.ndarray, c: np.ndarray) -> _Posed | None:
        """Agents near the camera posed at ``t_ns`` as one mesh, plus the pixel masks their
        images and shadows can touch."""
        ags = self.traffic.agents
        if not ags:
            return None
        stt = self.traffic.states_at(t_ns)
        H, W = self.cfg.height, self.cfg.width
        primary = np.zeros((H, W), bool)
        shadow = np.zeros((H, W), bool)
        verts, faces, tri_agent, mats, clss = [], [], [], [], []
        nv = 0
        sun = self.sun
        for i, ag in enumerate(ags):
            if not stt.active[i]:
                continue
            if (stt.x[i] - c[0]) ** 2 + (stt.y[i] - c[1]) ** 2 > AGENT_RANGE_M ** 2:
                continue
            lo, hi = self.ag_lo[i], self.ag_hi[i]
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                for z in (0.0, hi[2])])
            cy, sy = math.cos(stt.yaw[i]), math.sin(stt.yaw[i])
            wc = np.stack([cy * corners[:, 0] - sy * corners[:, 1] + stt.x[i],
                           sy * corners[:, 0] + cy * corners[:, 1] + stt.y[i], corners[:, 2]], 1)
            shadow_pts = wc - sun[None, :] * (wc[:, 2:3] / sun[2])
            seen = self._rect_mask(wc, R, c, primary)
            cast = self._rect_mask(np.concatenate([wc, shadow_pts]), R, c, shadow)
            if not (seen or cast):
                continue
            m = ag.template.mesh
            verts.append(posed_mesh(ag, stt.x[i], stt.y[i], stt.yaw[i], stt.phase[i]))
            faces.append(m.faces + nv)
            tri_agent.append(np.full(m.n_tris, i, np.int32))
            mats.append(m.material)
            clss.append(m.klass)
            nv += m.vertices.shape[0]
        if not verts:
            return None
        scene = self.o3d.t.geometry.RaycastingScene(nthreads=self.threads)
        scene.add_triangles(self.o3d.core.Tensor(np.concatenate(verts).astype(np.float32)),
                            self.o3d.core.Tensor(np.concatenate(faces).astype(np.uint32)))
        return _Posed(scene, np.concatenate(tri_agent), np.concatenate(mats), np.concatenate(clss),
                      stt.x, stt.y, stt.yaw, primary.ravel(), shadow.ravel())

    def _cast(self, t_ns: int) -> _Cast:
        o3d = self.o3d
        pose = self.ego.camera_poses(np.array([t_ns], dtype=np.int64))[0]
        R, c = pose[:, :3], pose[:, 3]
        rays = np.empty((self.dirs_cam.shape[0], 6), np.float32)
        rays[:, :3] = c
        dirs = rays[:, 3:]
        dc = self.dirs_cam
        r32 = R.astype(np.float32)
        for j in range(3):  # R @ d per ray, without BLAS (its threads would only contend)
            dirs[:, j] = dc[:, 0] * r32[j, 0] + dc[:, 1] * r32[j, 1] + dc[:, 2] * r32[j, 2]
        dirs = dirs.copy()
        r = self.scene.cast_rays(o3d.core.Tensor(rays), nthreads=self.threads)
        t = r["t_hit"].numpy()
        prim = r["primitive_ids"].numpy().astype(np.int64)
        bary = r["primitive_uvs"].numpy()
        normal = r["primitive_normals"].numpy()
        dyn = np.zeros(t.shape, bool)
        posed = self._pose_agents(t_ns, R, c)
        if posed is not None and posed.primary.any():
            sel = np.flatnonzero(posed.primary)
            rd = posed.scene.cast_rays(o3d.core.Tensor(rays[sel]), nthreads=self.threads)
            td = rd["t_hit"].numpy()
            near = td < t[sel]
            if near.any():
                k = sel[near]
                dyn[k] = True
                t[k] = td[near]
                prim[k] = rd["primitive_ids"].numpy()[near]
                bary[k] = rd["primitive_uvs"].numpy()[near]
                normal[k] = rd["primitive_normals"].numpy()[near]
        flip = _dot(normal, dirs) > 0
        normal[flip] *= -1.0
        return _Cast(c, dirs, t, normal, dyn, prim, bary, posed)

    def cast_only(self, t_ns: int) -> np.ndarray:
        """Bare ray casting of one frame (static + posed agents), for benchmarks: z-depth (N,)."""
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
            sem[cst.dyn] = cst.agents.tri_cls[tri]
            inst[cst.dyn] = self.ag_ids[cst.agents.tri_agent[tri]]
        depth = np.where(hit, cst.t, 0.0).astype(np.float32)
        return depth, sem, inst

    # --- appearance -------------------------------------------------------------------
    def _surface(self, cst: _Cast, rows: np.ndarray, p: np.ndarray, nw: np.ndarray,
                 dynamic: bool, out: dict[str, np.ndarray], n_strip: int = 0) -> None:
        """Object-anchored shading inputs of the hits ``rows`` (sorted by material, the
        first ``n_strip`` on road-like strips) with world points ``p`` and normals
        ``nw``, written into the arrays of ``out`` (views of the same length): local
        point ``pl`` and normal ``nl``, strip ``uv``, ``colour``/``colour2``, ``seed``.
        float32: world coordinates stay below a few km (~0.1 mm)."""
        tri = cst.prim[rows]
        if dynamic:
            pa = cst.agents
            ai = pa.tri_agent[tri]
            ox, oy = pa.x[ai].astype(np.float32), pa.y[ai].astype(np.float32)
            yaw = pa.yaw[ai]
            c, s = np.cos(yaw).astype(np.float32), np.sin(yaw).astype(np.float32)
            out["colour"][:] = self.ag_colour[ai]
            out["colour2"][:] = self.ag_colour2[ai]
            out["seed"][:] = self.ag_seed[ai]
            out["uv"][:] = 0.0
            out["pl"][:, 2] = p[:, 2]
        else:
            oc = self.tri_frame[tri]  # x, y, z, cos, sin of the object
            ox, oy, c, s = oc[:, 0], oc[:, 1], oc[:, 3], oc[:, 4]
            cc = self.tri_colours[tri]
            out["colour"][:] = cc[:, :3]
            out["colour2"][:] = cc[:, 3:]
            out["seed"][:] = self.tri_seed[tri]
            uv = out["uv"]
            uv[n_strip:] = 0.0
            if n_strip:  # strip coordinates, only for the strip materials
                b = cst.bary[rows[:n_strip]]
                tuv = self.tri_uv[tri[:n_strip]]
                t0 = tuv[:, 0]
                uv[:n_strip] = t0 + (tuv[:, 1] - t0) * b[:, :1] + (tuv[:, 2] - t0) * b[:, 1:2]
            out["pl"][:, 2] = p[:, 2] - oc[:, 2]
        rx, ry = p[:, 0] - ox, p[:, 1] - oy
        pl, nl = out["pl"], out["nl"]
        pl[:, 0] = c * rx + s * ry
        pl[:, 1] = c * ry - s * rx
        nl[:, 0] = c * nw[:, 0] + s * nw[:, 1]
        nl[:, 1] = c * nw[:, 1] - s * nw[:, 0]
        nl[:, 2] = nw[:, 2]

    def _radiance(self, cst: _Cast) -> np.ndarray:
        """Linear radiance (N, 3) of one cast (before exposure and the camera curve).

        Hits are sorted once by (static/agent, material) so every shader works on a
        contiguous slice; lighting is computed in the same order."""
        cfg = self.cfg
        hit = np.isfinite(cst.t)
        out = np.empty((cst.t.shape[0], 3), np.float32)
        sky = np.flatnonzero(~hit)
        if sky.size:
            out[sky] = tx.sky(cst.dirs[sky] / self.dir_len[sky, None], 1.0 / cfg.focal_x)
        idx = np.flatnonzero(hit)
        if idx.size == 0:
            return out
        dyn = cst.dyn[idx]
        prim = cst.prim[idx]
        mat = self.static.material[np.where(dyn, 0, prim)]
        if dyn.any():
            mat = np.where(dyn, cst.agents.tri_mat[np.where(dyn, prim, 0)], mat)
        key = dyn.astype(np.int16) * 256 + mat  # int16: numpy's stable sort is a radix sort
        order = np.argsort(key, kind="stable")
        ks = key[order]
        rows = idx[order]
        t = cst.t[rows]
        d = cst.dirs[rows]
        nw = cst.normal[rows]
        dl = self.dir_len[rows]
        p = cst.origin.astype(np.float32) + d * t[:, None]
        n = rows.size
        ns = int(np.count_nonzero(~dyn))
        buf = {"pl": np.empty((n, 3), np.float32), "nl": np.empty((n, 3), np.float32),
               "uv": np.empty((n, 4), np.float32), "colour": np.empty((n, 3), np.float32),
               "colour2": np.empty((n, 3), np.float32), "seed": np.empty(n, np.int64)}
        if ns:
            n_strip = int(np.searchsorted(ks, _STRIP_MAX, side="right"))
            self._surface(cst, rows[:ns], p[:ns], nw[:ns], False, {k: v[:ns] for k, v in buf.items()},
                          n_strip=n_strip)
        if ns < n:
            self._surface(cst, rows[ns:], p[ns:], nw[ns:], True, {k: v[ns:] for k, v in buf.items()})
        pl, nl, uv, colour, colour2, seed = (buf[k] for k in ("pl", "nl", "uv", "colour", "colour2", "seed"))
        # metres per pixel: the geometric mean of the two footprint axes
        cos_inc = np.abs(_dot(nw, d)) / dl
        fp = t / np.float32(cfg.focal_x) / np.sqrt(np.maximum(cos_inc, 0.05))
        albedo = np.empty((rows.size, 3), np.float32)
        starts = np.concatenate([[0], np.flatnonzero(np.diff(ks)) + 1, [rows.size]])
        for a, b in zip(starts[:-1], starts[1:], strict=True):
            h = tx.Hits(pl=pl[a:b], nl=nl[a:b], uv=uv[a:b], colour=colour[a:b], colour2=colour2[a:b],
                        seed=seed[a:b], fp=fp[a:b], pothole_density=cfg.pothole_density)
            albedo[a:b] = tx.SHADERS[tx.M(int(ks[a]) % 256)](h)
        sun = self.sun.astype(np.float32)
        lit = np.maximum(nw[:, 0] * sun[0] + nw[:, 1] * sun[1] + nw[:, 2] * sun[2], 0.0)
        if cfg.shadows:  # cast shadows, up to SHADOW_RANGE_M (haze hides them farther)
            cand = np.flatnonzero((lit > 0) & (t < SHADOW_RANGE_M))
            if cand.size:
                rays = np.empty((cand.size, 6), np.float32)
                rays[:, :3] = p[cand] + nw[cand] * np.float32(0.03)
                rays[:, 3:] = sun
                occ = self.scene.test_occlusions(self.o3d.core.Tensor(rays), nthreads=self.threads).numpy()
                pa = cst.agents
                if pa is not None:
                    near = np.flatnonzero(pa.shadow[rows[cand]] & ~occ)
                    if near.size:
                        od = pa.scene.test_occlusions(self.o3d.core.Tensor(rays[near]),
                                                      nthreads=self.threads).numpy()
                        occ[near[od]] = True
                lit[cand[occ]] = 0.0
        light = (0.30 + 0.12 * nw[:, 2])[:, None] * np.array([0.85, 0.92, 1.0], np.float32)
        light += lit[:, None] * np.array([0.95, 0.9, 0.84], np.float32)
        fog = 1.0 - np.exp(-(t * dl) / np.float32(cfg.haze_m))
        col = albedo * light
        col += (self._haze - col) * fog[:, None]
        out[rows] = col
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
        img = np.sqrt(np.clip(rad * np.float32(1.15), 0.0, 1.0)) * np.float32(255.0)  # gamma 2
        if cfg.image_noise and cfg.image_noise_std > 0:
            rng = np.random.default_rng([cfg.seed, 0x1A6E, frame_index])
            img += rng.standard_normal(img.shape, dtype=np.float32) * np.float32(cfg.image_noise_std)
        H, W = cfg.height, cfg.width
        rgb = np.clip(np.rint(img), 0, 255).astype(np.uint8).reshape(H, W, 3)
        visible = np.bincount(inst, minlength=len(self.traffic) + 1)
        return RenderedFrame(rgb, depth.reshape(H, W), sem.reshape(H, W), inst.reshape(H, W), visible)
