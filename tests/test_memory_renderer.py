"""Renderer.release frees the renderer's GL objects and threads (moderngl does not
free them when the Python objects are collected), and a closed-loop run releases its
renderer when it ends, so a process that runs many loops does not keep them."""

from __future__ import annotations

import dataclasses

import pytest
from tpods_vision.rendering.renderer import RenderConfig, Renderer
from tpods_vision.rendering.scene import ModuleState, SceneConfig

from tpods_vision.closedloop.assemble import execute, resolve_scenario


def _gl_objects(r: Renderer) -> list:
    objs = [r.prog_scene, r.prog_plane, r._tag_tex, *r._table]
    for vao, *_, vbo in r._modules:
        objs += [vao, vbo]
    for draw, read, *_ in r._atlases.values():
        for fb in {draw, read}:
            objs += [fb, *fb.color_attachments, fb.depth_attachment]
    return [o for o in objs if o is not None]


def _released(obj) -> bool:
    return type(obj.mglo).__name__ == "InvalidObject"     # moderngl's released object


def test_release_frees_every_gl_object_and_the_pool() -> None:
    r = Renderer(RenderConfig())
    sc = SceneConfig(seed=1, modules=(ModuleState(0.0, 0.0, 0.0, 0.02, 0.0, 3.0),
                                      ModuleState(0.5, 0.0, 0.0)))
    r.render(sc, 0.0)
    r.render(sc, 0.1)
    objs = _gl_objects(r)
    assert len(objs) >= 10 and not any(_released(o) for o in objs)
    r.release()
    assert all(_released(o) for o in objs)
    assert r._pool._shutdown
    r.release()                                      # idempotent
    with pytest.raises(RuntimeError, match="released"):
        r.render(sc, 0.2)


def test_closed_loop_releases_its_renderer(monkeypatch) -> None:
    seen: list[list] = []
    real = Renderer.release

    def spy(self):
        objs = _gl_objects(self)
        real(self)
        seen.append(objs)

    monkeypatch.setattr(Renderer, "release", spy)
    sc = resolve_scenario("static-0.5m")
    sc = dataclasses.replace(sc, duration_s=0.3,
                             sensing=dataclasses.replace(sc.sensing, mode="vision"))
    out = execute(sc, None, progress=False)
    assert out.summary["detection_rate"] > 0 and len(seen) == 1
    assert len(seen[0]) >= 10 and all(_released(o) for o in seen[0])
