"""Uploads from browsers: refused early, bounded while in flight, never left on disk.

viser buffers an upload's parts in memory until the last one arrives and only then runs the
upload button's callback. :class:`UploadGuard` adds two message handlers behind viser's own
(viser 1.1 calls a message's handlers in registration order): a transfer whose *declared* size
is over the limit, or whose name cannot be a file name, is dropped at its first message; a
transfer whose parts add up to more than it declared, or a client whose unfinished transfers
hold more than the limit together, loses them. viser then ignores the rest of the parts.

:func:`save_upload` checks the finished file's name and size and writes it into its own temporary
folder; the caller deletes that folder (:func:`discard`) once the file is loaded or refused.
Notices name the upload as the user called it, never a server path.
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path

from softbody_server.errors import UserError

log = logging.getLogger("softbody.server")

MAX_UPLOAD_BYTES = 20 * 1024 * 1024
"""Largest upload accepted [bytes] (20 MiB), mesh or texture."""
MAX_NAME_BYTES = 255
"""Longest file name accepted [bytes of UTF-8] (a file-system limit)."""


def size_text(nbytes: float) -> str:
    """``nbytes`` in the unit of the limit (MiB)."""
    return f"{nbytes / 2**20:.1f} MiB"


def check_name(name: str) -> str:
    """The upload's own file name (no folders), or ``UserError``."""
    if not isinstance(name, str) or "\x00" in name:
        raise UserError("upload name contains a NUL byte")
    if len(name.encode("utf-8", "surrogatepass")) > MAX_NAME_BYTES:
        raise UserError(f"upload name is longer than {MAX_NAME_BYTES} bytes")
    base = Path(name.replace("\\", "/")).name
    if base in ("", ".", ".."):
        raise UserError(f"upload name {name[:40]!r} is not a file name")
    return base


def check_size(label: str, nbytes: int, limit: int) -> None:
    if nbytes > limit:
        raise UserError(
            f"{label}: {size_text(nbytes)} exceeds the {limit / 2**20:g} MiB upload limit"
        )


def save_upload(name: str, content: bytes, *, limit: int) -> tuple[str, Path]:
    """``(display name, path)`` of the upload written into a fresh temporary folder."""
    base = check_name(name)
    check_size(base, len(content), limit)
    folder = Path(tempfile.mkdtemp(prefix="softbody-upload-"))
    path = folder / base
    try:
        path.write_bytes(content)
    except OSError as exc:
        discard(path)
        raise UserError(f"{base}: could not be stored ({exc.strerror})") from None
    return base, path


def discard(path: Path | str | None) -> None:
    """Delete an upload's temporary folder (idempotent)."""
    if path is None:
        return
    folder = Path(path).parent
    if folder.name.startswith("softbody-upload-"):
        shutil.rmtree(folder, ignore_errors=True)


def public(text: str, path: Path | str | None, name: str) -> str:
    """``text`` with the server path of an upload replaced by the name the user gave it."""
    if path is None:
        return text
    return str(text).replace(str(path), name).replace(str(Path(path).parent) + "/", "")


class UploadGuard:
    """Drops oversized or malformed transfers while they arrive (see the module docstring).

    Args:
        server: the ``viser.ViserServer``.
        notify: ``notify(client_id, title, body)``.
        limit: bytes per upload and per client in flight.
    """

    def __init__(self, server, notify: Callable[[int, str, str], None], *, limit: int) -> None:
        from viser import _messages

        self.limit = limit
        self._notify = notify
        self._gui = server.gui
        self.dropped = 0
        interface = self._gui._websock_interface
        interface.register_handler(_messages.FileTransferStartUpload, self._on_start)
        interface.register_handler(_messages.FileTransferPart, self._on_part)

    def _states(self) -> dict:
        return self._gui._current_file_upload_states  # viser 1.1's in-flight transfers

    def _drop(self, client_id: int, transfer: str, reason: str) -> None:
        if self._states().pop(transfer, None) is not None:
            self.dropped += 1
            log.info("upload dropped: %s", reason)
            self._notify(client_id, "Upload rejected", reason)

    def _on_start(self, client_id: int, message) -> None:
        try:
            name = check_name(message.filename)
            check_size(name, int(message.size_bytes), self.limit)
        except UserError as exc:
            self._drop(client_id, message.transfer_uuid, str(exc))

    def _on_part(self, client_id: int, message) -> None:
        states = self._states()
        state = states.get(message.transfer_uuid)
        if state is None:
            return
        if state["transferred_bytes"] > max(int(state["total_bytes"]), 0):
            self._drop(client_id, message.transfer_uuid, "upload sent more than it declared")
            return
        held = sum(
            s["transferred_bytes"] for s in list(states.values()) if s["client_id"] == client_id
        )
        if held > self.limit:
            for transfer, s in list(states.items()):
                if s["client_id"] == client_id:
                    self._drop(
                        client_id,
                        transfer,
                        f"unfinished uploads hold more than the {self.limit / 2**20:g} MiB limit",
                    )


#: the largest mesh a browser may upload
MAX_UPLOAD_FACES = 300_000


class UploadActions:
    """The viewer's upload handlers (a mixin of :class:`~.app.ViewerApp`: it uses the app's
    ``panel``, ``reload``, ``_load_texture`` and ``_use_texture``)."""

    def upload_mesh(self, name: str, content: bytes, client=None) -> None:
        """A mesh file from a browser: checked here (name, size, parsed once, face count), so a
        bad file never reaches the simulation thread; then loaded. Its temporary file is
        deleted when refused, or when a later body replaces it. A refusal is a notification."""
        self.panel.run(client, "Upload", lambda: self._upload_mesh(name, content, client))

    def _upload_mesh(self, name: str, content: bytes, client) -> None:
        from softbody_server.assets import MESH_SUFFIXES
        from softbody_server.geometry.mesh import load_mesh

        base = check_name(name)
        if Path(base).suffix.lower() not in MESH_SUFFIXES:
            raise UserError(f"{base}: unsupported mesh type (use {', '.join(MESH_SUFFIXES)})")
        base, path = save_upload(base, content, limit=MAX_UPLOAD_BYTES)
        try:
            mesh = load_mesh(path)
            if len(mesh.faces) > MAX_UPLOAD_FACES:
                raise UserError(
                    f"{base}: {len(mesh.faces)} faces exceeds the {MAX_UPLOAD_FACES} face limit"
                )
        except UserError as exc:
            discard(path)
            raise UserError(public(str(exc), path, base)) from None
        except BaseException:
            discard(path)
            raise
        self.reload(str(path), client, upload=(base, path))

    def upload_texture(self, name: str, content: bytes, client=None) -> None:
        """A ``.npy`` volume texture from a browser; its temporary file goes once loaded."""
        self.panel.run(client, "Texture", lambda: self._upload_texture(name, content, client))

    def _upload_texture(self, name: str, content: bytes, client) -> None:
        base = check_name(name)
        if not base.lower().endswith(".npy"):
            raise UserError(f"{base}: expected a .npy file")
        base, path = save_upload(base, content, limit=MAX_UPLOAD_BYTES)
        try:
            volume = self._load_texture(path)
        except UserError as exc:
            raise UserError(public(str(exc), path, base)) from None
        finally:
            discard(path)
        self._use_texture(base, volume, client)
