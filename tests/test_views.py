"""Each browser's view is its own: two real viser clients (websockets speaking viser's protocol,
as a browser does) on one viewer; one switches its render mode and texture, the other's stays.
Physics parameters stay shared: one browser's change reaches the simulation and the other
browser's slider."""

from __future__ import annotations

from live import ViserClient, viewer_server, wait_for

from softbody_server.runtime import commands


class Browser(ViserClient):
    """A viser client (:class:`live.ViserClient`) that records every message it is sent."""

    def __init__(self, port: int) -> None:
        self.messages = []
        super().__init__(port)

    def on_messages(self, messages: list[dict]) -> None:
        self.messages.extend(messages)

    def node_names(self) -> set[str]:
        return {str(m.get("name")) for m in list(self.messages) if "name" in m}

    def updates_of(self, handle) -> list:
        uuid = handle._impl.uuid
        return [m["updates"] for m in list(self.messages)
                if m.get("type") == "GuiUpdateMessage" and m.get("uuid") == uuid]  # fmt: skip


def test_one_browsers_render_mode_and_texture_do_not_change_anothers():
    with viewer_server() as (app, loop):
        a = Browser(app.port)
        wait_for(lambda: len(app.views) == 1, what="the first view")
        a_id = next(iter(app.views))
        b = Browser(app.port)
        wait_for(lambda: len(app.views) == 2, what="the second view")
        b_id = next(i for i in app.views if i != a_id)
        va, vb = app.views[a_id], app.views[b_id]
        try:
            for c in (a_id, b_id):
                wait_for(lambda c=c: "/body/mesh/0" in app.node_names(c), what="mesh nodes")
            # Browser A switches to particles and the wood texture with its own controls.
            a.set_value(va.gui_mode, "particles")
            a.set_value(va.gui_texture, "wood")
            wait_for(lambda: "/body/particles" in app.node_names(a_id), what="A's particles")
            wait_for(lambda: va.texture_name == "wood", what="A's texture")
            # B is untouched: its mode, texture, nodes and controls, and it was sent no
            # particle node at all.
            assert vb.mode == "mesh" and vb.texture_name == app.texture_name != "wood"
            assert "/body/particles" not in app.node_names(b_id)
            assert vb.gui_mode.value == "mesh" and vb.gui_texture.value != "wood"
            wait_for(lambda: "/body/particles" in a.node_names(), what="A sent its particles")
            assert "/body/particles" not in b.node_names()
            # The subscription carries what both need (A: particle stress, B: the mesh).
            assert {"particle_stress", "mesh"} <= app.subscription.outputs
            # The browsers' views differ, so each has its own nodes: a drag on B's own mesh
            # (its scope: B's client id) grabs the body.
            from test_grab import _drag_message

            assert va.shown and vb.shown and not app.shared_view.shown
            point = vb.nodes.handles()[0].vertices[0]
            name = app.drag_node_names(b_id)[0]  # B's draggable node (the mesh's hull)
            b.send(_drag_message("start", point, point, str(b_id), name))
            wait_for(lambda: app._grab is not None, what="B's grab")
            b.send(_drag_message("end", point, point, str(b_id), name))
            wait_for(lambda: app._grab is None, what="B's grab released")
            # A shared physics parameter: A's change reaches the simulation and B's slider.
            k = float(app.gui_k.value) * 0.5
            a.set_value(app.gui_k, k)
            wait_for(lambda: loop.simulator.params.stiffness == k, what="the stiffness")
            wait_for(lambda: any(u.get("value") == k for u in b.updates_of(app.gui_k)),
                     what="B's stiffness slider")  # fmt: skip
            # A goes back to the mesh and B's texture: both show the same again, so one set of
            # nodes is broadcast to both (viser serialises it once).
            a.set_value(va.gui_mode, "mesh")
            a.set_value(va.gui_texture, vb.texture_name)
            wait_for(lambda: app.shared_view.shown and not va.shown and not vb.shown,
                     what="the shared nodes")  # fmt: skip
            # A leaves: its view goes, B's stays; outputs follow B alone.
            a.close()
            wait_for(lambda: a_id not in app.views, what="A's view removed")
            assert b_id in app.views and vb.mode == "mesh"
            assert "/body/mesh/0" in app.node_names(b_id)
        finally:
            a.close()
            b.close()


def test_a_frame_taken_before_a_views_outputs_does_not_leave_it_without_a_body():
    """A browser connects (or switches mode) while a frame made for the old outputs is on its way:
    the view's nodes are not built from a frame that lacks what they show (the mesh), and the body
    comes once a frame has it. Before, the view counted as built with no mesh node, and a body at
    rest never appeared on that page (bench_thin_link's "the page showed no body")."""
    import dataclasses

    with viewer_server() as (app, loop):
        a = Browser(app.port)
        try:
            wait_for(lambda: len(app.views) == 1, what="the view")
            wait_for(lambda: "/body/mesh/0" in app.node_names(), what="mesh nodes")
            wait_for(lambda: app._frame is not None and app._frame.mesh is not None,
                     what="a frame with the mesh")  # fmt: skip
            stale = dataclasses.replace(app._frame, mesh=None)  # the outputs before the browser
            with app._lock:
                app.shared_view.needs_rebuild = True  # as a connect or a mode switch leaves it
            app._apply_frame(stale)
            # the view waits for a frame with the mesh (the stale frame asked the loop for one)
            wait_for(lambda: not app.shared_view.needs_rebuild, what="the view rebuilt")
            assert "/body/mesh/0" in app.node_names()
            assert len(app.body_nodes()[0].vertices) > 0
        finally:
            a.close()


def test_a_browser_joining_or_leaving_leaves_the_others_nodes_alone():
    """Another browser connecting or leaving does not remove and remake the shown nodes: the new
    one is replayed their latest state by viser. (Remaking them removed every browser's skinned
    meshes, and viser's client can throw in a removed skinned mesh's cleanup and unmount the
    whole page: ``scripts/probe_skinned_remove.py``.)"""

    def removals(browser) -> list:
        return [m for m in list(browser.messages) if m.get("type") == "RemoveSceneNodeMessage"
                and str(m.get("name", "")).startswith("/body/")]  # fmt: skip

    with viewer_server() as (app, loop):
        a = Browser(app.port)
        b = c = None
        try:
            wait_for(lambda: "/body/mesh/0" in a.node_names(), what="A's mesh")
            shown = [id(h) for h in app.body_nodes()]
            b = Browser(app.port)
            wait_for(lambda: len(app.views) == 2, what="the second view")
            # B is shown the body (the broadcast nodes' state, replayed) and A loses nothing
            wait_for(lambda: "/body/mesh/0" in b.node_names(), what="B's mesh")
            c = Browser(app.port)
            wait_for(lambda: len(app.views) == 3, what="the third view")
            b.close()
            wait_for(lambda: len(app.views) == 2, what="B gone")
            wait_for(lambda: "/body/mesh/0" in c.node_names(), what="C's mesh")
            loop.send(commands.Reset()).result(10)  # frames keep going to the same nodes
            wait_for(lambda: app.stream.frames >= 3, what="frames")
            assert [id(h) for h in app.body_nodes()] == shown
            assert not removals(a) and not removals(c), removals(a)[:3]
        finally:
            for browser in (a, b, c):
                if browser is not None:
                    browser.close()
