"""Opening a mission's services from Python with the iceoryx2 binding, and reading map snapshots
in place in shared memory.

A mission's processes live in one iceoryx2 domain: every file of it starts with ``<domain>_``
(the launcher logs ``processes started in domain <domain>``). A reader opens a service without
asking for any QoS, so it connects to the one the pipeline sized; the pipeline admits
``pipeline.spare_ports`` such extra readers per service.
"""

import ctypes
import time

import iceoryx2 as iox2
import numpy as np

from .contract import (
    CONTRACT_VERSION,
    SNAPSHOT_LAYOUT,
    STATUS,
    SnapshotHeader,
    StatusEvent,
    service_name,
)

# A peer creating a service on a loaded machine may take longer than iceoryx2's default second.
CREATION_TIMEOUT_S = 5


def node(domain, name):
    """A node of the mission in ``domain``, named ``name``."""
    config = iox2.config.default()
    config.global_cfg.prefix = iox2.FileName.new(f"{domain}_")
    config.global_cfg.creation_timeout = iox2.Duration.from_secs(CREATION_TIMEOUT_S)
    return (
        iox2.NodeBuilder.new()
        .name(iox2.NodeName.new(name))
        .config(config)
        .create(iox2.ServiceType.Ipc)
    )


# Open failures that waiting can cure: the pipeline's processes are still creating the service
# (a reader started beside the launcher comes first), or a dead peer's files are being removed.
_TRANSIENT = ("DoesNotExist", "HangsInCreation", "IsMarkedForDestruction", "ServiceInCorruptedState",
              "ExceedsMaxNumberOfNodes", "InternalFailure")


def _open(builder, retry_s):
    deadline = time.monotonic() + retry_s
    while True:
        try:
            return builder().open()
        except iox2.PublishSubscribeOpenError as e:
            if not any(t in repr(e) for t in _TRANSIENT) or time.monotonic() >= deadline:
                raise
            time.sleep(0.005)


def open_service(n, leaf, payload, header=None, retry_s=10.0):
    """The contract's service `leaf` with its payload (a mirror, or ``iox2.Slice[c_double]``)
    and user header, without QoS; waits up to ``retry_s`` for the pipeline to create it."""

    def builder():
        b = n.service_builder(iox2.ServiceName.new(service_name(leaf))).publish_subscribe(payload)
        return b if header is None else b.user_header(header)

    return _open(builder, retry_s)


def open_snapshots(n, retry_s=10.0):
    """The snapshot service: ``[f64]`` payload (mean, then covariance) under a SnapshotHeader."""
    return open_service(n, "snapshot", iox2.Slice[ctypes.c_double], SnapshotHeader, retry_s)


def open_status(n, retry_s=10.0):
    """The status stream: StatusEvent, no header. Its publishers wait for every reader to take
    each event (nothing is lost), so a reader must keep reading it."""
    return open_service(n, "status", StatusEvent, None, retry_s)


class SnapshotError(ValueError):
    """A snapshot that does not describe a map: names the field and its value."""


class Snapshot:
    """A received map snapshot, read where fusion wrote it.

    ``mean`` (rows x cols) and ``cov`` (n x n) are read-only numpy arrays over the sample's
    shared memory: nothing is copied, and they are valid only while this object is held (call
    ``release`` or drop it to give the sample back; a subscriber may hold two at once). A tiled
    map's snapshot (``header.layout`` = SNAPSHOT_LAYOUT.TILED) holds the cells that changed
    since the previous version, ``rect`` (row, col, rows, cols; the whole map when ``whole``):
    ``mean`` and ``variance`` are that rectangle's, and ``cov`` is None. ``TiledMap`` keeps the
    whole map from them.
    """

    def __init__(self, sample):
        self._sample = sample
        self.header = SnapshotHeader.from_buffer_copy(sample.user_header().contents)
        h = self.header
        if h.contract != CONTRACT_VERSION:
            raise SnapshotError(
                f"snapshot header `contract` is {h.contract}, this reader speaks {CONTRACT_VERSION}"
            )
        n = h.rows * h.cols
        if h.layout not in (SNAPSHOT_LAYOUT.DENSE, SNAPSHOT_LAYOUT.TILED):
            raise SnapshotError(f"snapshot header `layout` is {h.layout}: neither dense (0) nor tiled (1)")
        self.tiled = h.layout == SNAPSHOT_LAYOUT.TILED
        if self.tiled:
            self.rect = (h.row, h.col, h.rect_rows, h.rect_cols)
            empty = self.rect == (0, 0, 0, 0)
            if not empty and not (h.rect_rows > 0 and h.rect_cols > 0
                                  and h.row + h.rect_rows <= h.rows
                                  and h.col + h.rect_cols <= h.cols):
                raise SnapshotError(
                    f"snapshot header `row, col, rect_rows, rect_cols` is {self.rect}: off the "
                    f"{h.rows} x {h.cols} map"
                )
            k = h.rect_rows * h.rect_cols
        else:
            self.rect = (0, 0, h.rows, h.cols)
            k = n
        self.whole = k == n
        want = 2 * k if self.tiled else n + n * n
        # The sample header counts the slice's elements (the binding's Slice.len() is in bytes).
        count = sample.header.number_of_elements
        if n == 0 or count != want:
            raise SnapshotError(
                f"snapshot payload has {count} values; `rows` {h.rows} x `cols` {h.cols} "
                f"(rectangle {self.rect[2]} x {self.rect[3]}) needs {want}"
            )
        payload = sample.payload()
        self.address = payload.as_ptr()
        if count == 0:
            flat = np.zeros(0)
        else:
            flat = np.ctypeslib.as_array((ctypes.c_double * count).from_address(self.address))
        flat.flags.writeable = False
        shape = (self.rect[2], self.rect[3])
        self.mean = flat[:k].reshape(shape)
        self._variances = flat[k:].reshape(shape) if self.tiled else None
        self.cov = None if self.tiled else flat[n:].reshape(n, n)

    @property
    def variance(self):
        """The variance map (rows x cols): a strided view of the covariance's diagonal, or the
        variances of a tiled map's rectangle."""
        if self.tiled:
            return self._variances
        return np.diagonal(self.cov).reshape(self.header.rows, self.header.cols)

    def trace(self):
        """Tr(P); of a tiled map's rectangle only (``TiledMap.trace`` for the whole map)."""
        return float(self.variance.sum()) if self.tiled else float(np.trace(self.cov))

    def release(self):
        """Gives the sample back to fusion; the arrays must not be used after this."""
        self.mean = self.cov = self._variances = None
        if self._sample is not None:
            self._sample.delete()
            self._sample = None


class TiledMap:
    """A tiled map's whole mean and variances (rows x cols, copies), kept from its snapshots:
    each holds the cells changed since the version before, and a key frame the whole map.
    ``take`` applies one and says whether the map is now that snapshot's; after a missed version
    it waits for the next key frame (fusion sends one at least every KEYFRAME_EVERY versions).
    ``header`` is the version held (None while waiting), ``last`` the last one applied."""

    def __init__(self):
        self.mean = self.variance = None
        self.header = self.last = None

    def take(self, snap):
        h = snap.header
        held = self.header if self.header is not None and self.header.epoch == h.epoch else None
        if not snap.whole and held is not None and h.version <= held.version:
            return True  # a version held already
        if snap.whole or (held is not None and h.version == held.version + 1):
            if self.mean is None:
                self.mean = np.empty((h.rows, h.cols))
                self.variance = np.empty((h.rows, h.cols))
            row, col, rows, cols = snap.rect
            self.mean[row:row + rows, col:col + cols] = snap.mean
            self.variance[row:row + rows, col:col + cols] = snap.variance
            self.header = self.last = h
            return True
        self.header = None
        return False

    def trace(self):
        return float(self.variance.sum())


class SnapshotReader:
    """Subscribes to a mission's snapshots; ``receive`` returns the oldest unread one or None (a
    dense map's service keeps one, the newest; a tiled map's the newest KEYFRAME_EVERY)."""

    def __init__(self, domain, name="python-reader"):
        self.node = node(domain, name)
        self.service = open_snapshots(self.node)
        self.subscriber = self.service.subscriber_builder().create()
        self.status = open_status(self.node).subscriber_builder().create()
        self.finished = False

    def receive(self):
        sample = self.subscriber.receive()
        return None if sample is None else Snapshot(sample)

    def poll_status(self):
        """Reads the status events waiting; True once the recorder said FINISHED (the mission's
        run directory is written and everyone may leave)."""
        while (sample := self.status.receive()) is not None:
            if sample.payload().contents.kind == STATUS.FINISHED:
                self.finished = True
        return self.finished

    def publishers(self):
        """Snapshot publishers alive: 0 once fusion has left (or while it restarts)."""
        return self.service.dynamic_config.number_of_publishers

    def wait(self, seconds):
        """Sleeps; False once SIGINT or SIGTERM arrived."""
        try:
            self.node.wait(iox2.Duration.from_secs_f64(seconds))
            return True
        except iox2.NodeWaitFailure:
            return False
