"""Adapter from a recipe's sequence plan to ``rendering.Renderer`` and back.

One :class:`DatasetRenderer` per worker process: it owns one ``rendering.Renderer``
(GL context, textures, buffers created once) and, per sequence, sets the sensor's
exposure and read noise, the light and the table texture drawn by
:func:`datasets.plan.plan_sequence`. The scene seed (rig mounting errors, table
texture pattern) is the dataset seed, so the physical rig and each table texture are
the same in every sequence; the sensor noise of frame i comes from the plan's frame
seed (``rng`` argument of ``Renderer.render``), never from the renderer's own
time-derived default.

The renderer's truth is reshaped here into the dataset's (cameras keyed by name,
modules keyed ``module``); tags whose corners are not all in front of the camera
(z > near) and inside the lens's valid field are dropped, since their "projections"
are not image positions.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
from tpods_vision.datasets.plan import SequencePlan
from tpods_vision.datasets.randomise import FrameRandomisation
from tpods_vision.datasets.recipe import Recipe

from tpods_vision.geometry import invert
from tpods_vision.model.params import ModuleParams
from tpods_vision.vision.camera import CameraConfig
from tpods_vision.vision.rig import module_tags, tag_corners_t


class DatasetRenderer:
    """Renders the instants of sequence plans of one recipe.

    Parameters
    ----------
    recipe : Recipe
        The recipe (camera model, rig, sensor switches).
    """

    def __init__(self, recipe: Recipe):
        from tpods_vision.rendering.imaging import SensorConfig
        from tpods_vision.rendering.renderer import RenderConfig, Renderer
        from tpods_vision.rendering.scene import (
            LightConfig,
            ModuleGeometry,
            SceneConfig,
            TableConfig,
        )

        self.recipe = recipe
        cam = recipe.camera
        sensor = SensorConfig(color=cam.color, vignetting=cam.vignetting,
                              shot_noise=cam.noise, motion_blur=True)
        if not cam.noise:
            sensor = replace(sensor, read_noise_e=0.0)
        self._sensor0 = sensor
        cfg = RenderConfig(camera=CameraConfig(resolution=cam.resolution,
                                               distortion=cam.distortion,
                                               calibration_file=cam.calibration_file),
                           sensor=sensor, supersample=cam.supersample)
        self.geometry = ModuleGeometry(params=ModuleParams(), rig=recipe.rig)
        self.renderer = Renderer(cfg, self.geometry)
        self._Scene, self._Light, self._Table = SceneConfig, LightConfig, TableConfig
        self.near_m = cfg.near_m
        self._cover = self.renderer.undistort_cover()
        self._intrinsics0 = self.renderer.intrinsics
        self._tag_pts = self._tag_points(self.geometry)

    def _tag_points(self, geometry) -> dict:
        edge = geometry.edge_m
        return {k: [(t.tag_id, t.T_b_t[:3, :3], t.T_b_t[:3, 3], tag_corners_t(t.edge_m))
                    for t in module_tags(k, geometry.rig, edge)]
                for k in range(self.recipe.scene.modules)}

    def _scene(self, plan: SequencePlan, i: int):
        l_ = plan.light_dir_w
        light = self._Light(directional=plan.light_intensity,
                            azimuth_deg=float(np.degrees(np.arctan2(l_[1], l_[0]))),
                            elevation_deg=float(np.degrees(np.arcsin(np.clip(l_[2], -1, 1)))))
        table = self._Table(texture=plan.table_texture,
                            texture_px=self.recipe.camera.table_texture_px)
        base = self._Scene(seed=self.recipe.dataset.seed, light=light, table=table)
        return base.with_states(plan.states[i])

    def render_instant(self, plan: SequencePlan, i: int, draw: FrameRandomisation | None = None
                       ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """Images and dataset-shaped truth of index ``i`` of ``plan``.

        ``draw``: the frame's domain randomisation (``datasets.randomise``); None (a
        recipe without ``[randomise]``) takes the plain path, unchanged.

        Returns
        -------
        images : dict camera -> uint8 image
        truth : dict with "modules" [{module, T_w_b, state}] and "cameras" {name: {module,
            face, T_w_c, T_b_c, intrinsics, tags [{id, module, face, corners_px (4, 2),
            visible, in_image, facing, occluded}]}}
        """
        if draw is not None:
            return self._render_randomised(plan, i, draw)
        cam = self.recipe.camera
        full_well = self._sensor0.full_well_e
        read_e = plan.read_noise_dn * full_well / 255.0 if cam.noise else 0.0
        # per-sequence sensor settings; the optics (supersample, vignetting) never change,
        # so the renderer's cached maps stay valid
        self.renderer.cfg = replace(self.renderer.cfg, sensor=replace(
            self._sensor0, exposure_s=plan.exposure_s, read_noise_e=read_e))
        scene = self._scene(plan, i)
        rng = np.random.default_rng(plan.frame_seeds[i])
        res = self.renderer.render(scene, float(plan.times[i]), rng)
        return res.images, self._dataset_truth(res.truth)

    def _dataset_truth(self, tr: dict[str, Any], covers: dict | None = None) -> dict[str, Any]:
        """The renderer's truth reshaped for the dataset (``covers``: per-camera pinhole
        covers when cameras have their own lenses)."""
        T_w_b = {m["index"]: np.asarray(m["T_w_b"]) for m in tr["modules"]}
        cams = {}
        for c in tr["cameras"]:
            T_c_w = invert(np.asarray(c["T_w_c"]))
            cover = self._cover if covers is None else covers[c["name"]]
            tags = []
            for t in c["tags"]:
                if not self._in_front(t["module"], t["id"], T_c_w @ T_w_b[t["module"]],
                                      cover):
                    continue
                tags.append({"id": t["id"], "module": t["module"], "face": t["face"],
                             "corners_px": np.asarray(t["corners_px"], dtype=np.float64),
                             "visible": t["visible"], "in_image": t["in_image"],
                             "facing": t["facing"], "occluded": t["occluded"]})
            cams[c["name"]] = {"module": c["module"], "face": c["face"], "T_w_c": c["T_w_c"],
                               "T_b_c": c["T_b_c"], "intrinsics": c["intrinsics"],
                               "tags": tags}
        modules = [{"module": m["index"], "T_w_b": m["T_w_b"], "state": m["state"]}
                   for m in tr["modules"]]
        return {"modules": modules, "cameras": cams}

    def draws(self, plan: SequencePlan) -> list[FrameRandomisation] | None:
        """The domain randomisation of every frame of ``plan`` (None: the recipe has none)."""
        if not self.recipe.randomise.active:
            return None
        from tpods_vision.datasets.randomise import draw_sequence

        return draw_sequence(self.recipe, plan, self._intrinsics0, self._sensor0,
                             self.recipe.cameras)

    def _render_randomised(self, plan: SequencePlan, i: int, d: FrameRandomisation
                           ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """One instant with the draws of ``d`` (see :mod:`datasets.randomise`)."""
        from tpods_vision.datasets.randomise import profile_optics, sequence_sensor
        from tpods_vision.rendering.scene import ModuleGeometry

        from tpods_vision.vision.camera import CameraIntrinsics

        r = self.renderer
        rig = self.recipe.rig
        if "tag" in d.randomised:
            rig = replace(rig, tag_edge_mm=d.tag_edge_m * 1000.0)
        leds = d.led_specs()
        if (rig != self.geometry.rig or leds != self.geometry.leds
                or d.tag_family != self.geometry.tag_family):
            # tag size, family and LEDs of the sequence: meshes, textures and corners
            self.geometry = ModuleGeometry(params=self.geometry.params, rig=rig, leds=leds,
                                           tag_family=d.tag_family)
            r.use_module_geometry(self.geometry)
            self._tag_pts = self._tag_points(self.geometry)
        sensor = replace(sequence_sensor(self.recipe, plan, self._sensor0, d.sensing_profile),
                         exposure_s=d.exposure_s, gain=d.sensor_gain)
        r.cfg = replace(r.cfg, sensor=sensor, optics=profile_optics(d.sensing_profile))
        light = self._Light(ambient=d.light_ambient, directional=d.light_directional,
                            azimuth_deg=d.light_azimuth_deg,
                            elevation_deg=d.light_elevation_deg, color=d.light_rgb)
        table = self._Table(texture=d.table_texture, texture_px=self.recipe.camera.table_texture_px,
                            albedo=d.table_albedo, contrast=d.table_contrast,
                            texture_seed=d.table_texture_seed)
        scene = self._Scene(seed=self.recipe.dataset.seed, light=light, table=table,
                            background=d.background, body_albedo=d.body_albedo,
                            distractors=d.distractors).with_states(plan.states[i])
        t = float(plan.times[i])
        nominal = self._intrinsics0
        lenses = {c: CameraIntrinsics(width=nominal.width, height=nominal.height, fx=ln.fx,
                                      fy=ln.fy, cx=ln.cx, cy=ln.cy, dist=ln.dist)
                  for c, ln in d.lenses.items()}
        if all(v == nominal for v in lenses.values()):
            r.use_intrinsics(nominal)
            res = r.render(scene, t, np.random.default_rng(plan.frame_seeds[i]))
            return res.images, self._dataset_truth(res.truth)
        # a lens per camera: one render per camera, each with a fresh generator of the
        # frame seed (camera c takes child c, as in a render of all cameras)
        images, cams, covers, modules = {}, [], {}, None
        for c in self.recipe.cameras:
            r.use_intrinsics(lenses[c], keep=lenses.values())  # the sequence's lenses stay
            res = r.render(scene, t, np.random.default_rng(plan.frame_seeds[i]), cameras=[c])
            images[c] = res.images[c]
            cams += res.truth["cameras"]
            covers[c] = r.undistort_cover()
            modules = res.truth["modules"]
        return images, self._dataset_truth({"modules": modules, "cameras": cams}, covers)

    def _in_front(self, module: int, tag_id: int, T_c_b: np.ndarray,
                  cover: tuple[float, float, float, float] | None = None) -> bool:
        """All four corners in front of the camera and inside the lens's valid field.

        The valid field is the renderer's pinhole cover (normalised x/z, y/z range in
        which OpenCV's distortion polynomial is used and monotonic); outside it the
        polynomial's "projections" run to 1e8 px and mean nothing.
        """
        x0, x1, y0, y1 = self._cover if cover is None else cover
        for tid, R, t, corners in self._tag_pts[module]:
            if tid == tag_id:
                p = corners @ (T_c_b[:3, :3] @ R).T + (T_c_b[:3, :3] @ t + T_c_b[:3, 3])
                if not np.all(p[:, 2] > self.near_m):
                    return False
                xy = p[:, :2] / p[:, 2:]
                return bool(np.all((xy[:, 0] >= x0) & (xy[:, 0] <= x1)
                                   & (xy[:, 1] >= y0) & (xy[:, 1] <= y1)))
        raise KeyError(f"tag {tag_id} is not on module {module}")
