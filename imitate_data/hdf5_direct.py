"""Read the episodes of Minari HDF5 files in bulk, without opening each dataset through HDF5.

Flattening a split touches every dataset of every episode: 45k episodes x 5 arrays for
hopper-random+expert. Opening an HDF5 dataset costs about 20-50 us in libhdf5 itself (measured
through ctypes as well as h5py; see ``benchmarks/bench_load.py``), so no h5py-based reader gets
that pass below 5-10 s. This module finds the arrays itself: the files imitate-data writes
(h5py's defaults: superblock 0, version-1 object headers, symbol-table groups, contiguous
uncompressed datasets) are walked with ``struct`` on a memory map, and each array is a view of
the mapped bytes. h5py is still used where libhdf5 is fast: opening the file and listing the
root group's links (one C loop over all of them).

Nothing found here is trusted on its own: ``EpisodeReader.episode`` returns raw views, and the
caller (``transition_cache.flatten``) checks every episode's sha256 against its attribute and the
dataset's ``content_sha256``; an episode whose digest disagrees is read again through h5py
before anything is called damaged. Any structure this reader does not know (another superblock
or header version, chunked, compressed, compact or external storage, committed datatypes, a
datatype other than the one h5py reports for the file's first episode) raises ``Unsupported``,
and that episode is read through h5py: other writers' files load, only slower.
"""
from __future__ import annotations

import math
import mmap
import struct
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

SIGNATURE = b"\x89HDF\r\n\x1a\n"
UNDEFINED = 0xFFFFFFFFFFFFFFFF
# Object header message types (HDF5 file format specification, section IV.A.2).
DATASPACE, DATATYPE, EXTERNAL_FILES, LAYOUT, FILTERS, ATTRIBUTE, CONTINUATION, SYMBOL_TABLE = (
    0x01, 0x03, 0x07, 0x08, 0x0B, 0x0C, 0x10, 0x11)
_VLEN, _STRING = 9, 3  # datatype classes


class Unsupported(Exception):
    """A structure this reader does not parse: read the episode through h5py instead."""


def _view(buffer: mmap.mmap, dtype: np.dtype, dims: tuple[int, ...], start: int, nbytes: int) -> np.ndarray:
    count = math.prod(dims)
    if nbytes != count * dtype.itemsize:
        raise Unsupported(f"{nbytes} bytes stored for shape {dims}")
    if count == 0:
        return np.empty(dims, dtype)
    if start + nbytes > len(buffer):
        raise Unsupported(f"bytes {start}..{start + nbytes} lie outside the file ({len(buffer)} bytes)")
    return np.frombuffer(buffer, dtype, count, start).reshape(dims)


@dataclass(frozen=True)
class _Layout:
    """The object header of one dataset of the first episode, as a template: another episode's
    dataset of the same name is read at once if its header equals this one everywhere but in its
    dimensions and data address (both parsed from it), else parsed in full."""

    header: bytes
    dims_at: int  # offsets in the header
    dims_size: int  # dims and, if present, max dims
    data_at: int  # address and size of the data (16 bytes)
    rank: int
    dtype: np.dtype

    def read(self, buffer: mmap.mmap, address: int) -> np.ndarray | None:
        h, d, e, a = self.header, self.dims_at, self.dims_at + self.dims_size, self.data_at
        if (buffer[address:address + d] != h[:d] or buffer[address + e:address + a] != h[e:a]
                or buffer[address + a + 16:address + len(h)] != h[a + 16:]):
            return None
        return _view(buffer, self.dtype, struct.unpack_from(f"<{self.rank}Q", buffer, address + d),
                     *struct.unpack_from("<QQ", buffer, address + a))


class EpisodeReader:
    """The episode groups of one HDF5 file, read from a memory map of it.

    ``episode(name, keys)`` -> ({key: array view}, {attribute: str}) for the group ``/name``;
    views stay valid until ``close``. Raises ``Unsupported`` (see the module docstring)."""

    def __init__(self, path: Path, h5file: h5py.File, string_attrs: tuple[str, ...]):
        self.path, self._h5 = path, h5file
        self._string_attrs = {name.encode() for name in string_attrs}
        self._file = open(path, "rb")
        try:
            self._map = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
        except (OSError, ValueError):  # an empty file cannot be mapped
            self._file.close()
            raise
        self._size = len(self._map)
        self._heaps: dict[int, dict[int, bytes]] = {}  # global heap collection address -> objects
        # dataset name -> (datatype message, numpy dtype h5py gives it) of the file's first episode
        self._datatypes: dict[bytes, tuple[bytes, np.dtype]] = {}
        self._layouts: dict[bytes, _Layout] = {}  # dataset name -> the header every episode's is checked against
        self._roots: dict[bytes, int] | None = None  # root group: link name -> object header address
        self.supported = self._map[:8] == SIGNATURE and self._map[8] == 0 and self._map[13:15] == b"\x08\x08"

    def close(self) -> None:
        try:
            self._map.close()
        except BufferError:  # a view is still referenced (e.g. by a traceback): the GC closes it
            pass
        self._file.close()

    def _root_links(self) -> dict[bytes, int]:
        if self._roots is None:
            links: dict[bytes, int] = {}

            def visit(name: bytes, info) -> None:
                if info.type == h5py.h5l.TYPE_HARD:
                    links[name] = info.u

            self._h5.id.links.iterate(visit, info=True)
            self._roots = links
        return self._roots

    def _check(self, start: int, length: int) -> None:
        if start < 0 or length < 0 or start + length > self._size:
            raise Unsupported(f"bytes {start}..{start + length} lie outside the file ({self._size} bytes)")

    def _messages(self, address: int) -> list[tuple[int, int, int]]:
        """(type, offset of its data, size) of every message of the version-1 object header at ``address``."""
        self._check(address, 16)
        version, _, count, _, size = struct.unpack_from("<BBHII", self._map, address)
        if version != 1:
            raise Unsupported(f"object header version {version}")
        blocks, out = [(address + 16, size)], []
        while blocks:
            start, length = blocks.pop(0)
            self._check(start, length)
            p, end = start, start + length
            while p + 8 <= end:
                kind, msg_size, flags = struct.unpack_from("<HHB", self._map, p)
                if flags & 0x02:
                    raise Unsupported("a shared (committed) message")
                if kind == CONTINUATION:
                    blocks.append(struct.unpack_from("<QQ", self._map, p + 8))
                elif kind:
                    out.append((kind, p + 8, msg_size))
                p += 8 + msg_size
        if len(out) > count:
            raise Unsupported("more messages than the header counts")
        return out

    def _children(self, messages: list[tuple[int, int, int]]) -> dict[bytes, int]:
        """Name -> object header address of a symbol-table group's members."""
        tables = [offset for kind, offset, _ in messages if kind == SYMBOL_TABLE]
        if len(tables) != 1:
            raise Unsupported("not a symbol-table group")
        btree, heap = struct.unpack_from("<QQ", self._map, tables[0])
        self._check(heap, 32)
        if self._map[heap:heap + 4] != b"HEAP":
            raise Unsupported("no local heap")
        heap_size, _, heap_data = struct.unpack_from("<QQQ", self._map, heap + 8)
        self._check(heap_data, heap_size)
        children, nodes = {}, [btree]
        while nodes:
            node = nodes.pop()
            self._check(node, 24)
            if self._map[node:node + 4] != b"TREE" or self._map[node + 4] != 0:
                raise Unsupported("no group B-tree node")
            level, used = self._map[node + 5], struct.unpack_from("<H", self._map, node + 6)[0]
            self._check(node + 24, 16 * used + 8)
            kids = [struct.unpack_from("<Q", self._map, node + 24 + 8 + 16 * k)[0] for k in range(used)]
            if level:
                nodes.extend(kids)
                continue
            for snod in kids:
                self._check(snod, 8)
                if self._map[snod:snod + 4] != b"SNOD":
                    raise Unsupported("no symbol table node")
                n = struct.unpack_from("<H", self._map, snod + 6)[0]
                self._check(snod + 8, 40 * n)
                for e in range(n):
                    name_at, address = struct.unpack_from("<QQ", self._map, snod + 8 + 40 * e)
                    start = heap_data + name_at
                    stop = self._map.find(b"\0", start, heap_data + heap_size)
                    if name_at >= heap_size or stop < 0:
                        raise Unsupported("a link name outside the local heap")
                    children[self._map[start:stop]] = address
        return children

    def _heap_object(self, collection: int, index: int) -> bytes:
        if collection not in self._heaps:
            self._check(collection, 16)
            if self._map[collection:collection + 4] != b"GCOL":
                raise Unsupported("no global heap collection")
            size = struct.unpack_from("<Q", self._map, collection + 8)[0]
            self._check(collection, size)
            objects, p, end = {}, collection + 16, collection + size
            while p + 16 <= end:
                number, _, _, length = struct.unpack_from("<HHIQ", self._map, p)
                if number == 0:
                    break
                self._check(p + 16, length)
                objects[number] = self._map[p + 16:p + 16 + length]
                p += 16 + (length + 7) // 8 * 8
            self._heaps[collection] = objects
        try:
            return self._heaps[collection][index]
        except KeyError:
            raise Unsupported("a string outside its global heap collection") from None

    def _attribute(self, offset: int) -> tuple[bytes, str | None]:
        """(name, value) of a version-1 attribute message; value None unless it is a string attribute."""
        version, _, name_size, type_size, space_size = struct.unpack_from("<BBHHH", self._map, offset)
        if version != 1:
            raise Unsupported(f"attribute message version {version}")
        pad = lambda n: (n + 7) // 8 * 8  # noqa: E731
        name = self._map[offset + 8:offset + 8 + name_size].rstrip(b"\0")
        if name not in self._string_attrs:
            return name, None
        type_at = offset + 8 + pad(name_size)
        data_at = type_at + pad(type_size) + pad(space_size)
        if self._map[type_at + pad(type_size)] not in (1, 2) or self._map[type_at + pad(type_size) + 1] != 0:
            raise Unsupported("a string attribute that is not scalar")
        kind = self._map[type_at] & 0x0F
        if kind == _VLEN and self._map[type_at + 1] & 0x0F == 1:  # variable-length string
            length, collection, index = struct.unpack_from("<IQI", self._map, data_at)
            value = self._heap_object(collection, index)[:length]
        elif kind == _STRING:
            value = self._map[data_at:data_at + struct.unpack_from("<I", self._map, type_at + 4)[0]]
            value = value.split(b"\0", 1)[0]
        else:
            raise Unsupported(f"attribute {name!r} of datatype class {kind}")
        try:
            return name, value.decode()
        except UnicodeDecodeError:
            raise Unsupported(f"attribute {name!r} is not UTF-8") from None

    def _array(self, name: bytes, address: int, group: str) -> np.ndarray:
        known = self._layouts.get(name)
        if known is not None and (array := known.read(self._map, address)) is not None:
            return array
        messages = {}
        for kind, offset, size in self._messages(address):
            if kind in (EXTERNAL_FILES, FILTERS):
                raise Unsupported("external or filtered storage")
            messages.setdefault(kind, (offset, size))
        if not {DATASPACE, DATATYPE, LAYOUT} <= set(messages):
            raise Unsupported("not a dataset")
        offset, size = messages[DATATYPE]
        datatype = self._map[offset:offset + size]
        if name not in self._datatypes:  # learnt from h5py on the file's first episode
            self._datatypes[name] = (datatype, self._h5[f"{group}/{name.decode()}"].dtype)
        expected, dtype = self._datatypes[name]
        if datatype != expected:
            raise Unsupported(f"{name!r} has another datatype than in the first episode read")
        space, _ = messages[DATASPACE]
        version, rank, flags = self._map[space], self._map[space + 1], self._map[space + 2]
        if version not in (1, 2) or (version == 2 and self._map[space + 3] != 1):
            raise Unsupported(f"dataspace version {version}")
        dims_at = space + (8 if version == 1 else 4)
        layout, _ = messages[LAYOUT]
        if self._map[layout] != 3 or self._map[layout + 1] != 1:
            raise Unsupported("not contiguous storage (layout version 3)")
        header_end = address + 16 + struct.unpack_from("<I", self._map, address + 8)[0]
        if known is None and all(offset + size <= header_end for offset, size in messages.values()):
            self._layouts[name] = _Layout(bytes(self._map[address:header_end]), dims_at - address,
                                          8 * rank * (2 if flags & 1 else 1), layout + 2 - address, rank, dtype)
        return _view(self._map, dtype, struct.unpack_from(f"<{rank}Q", self._map, dims_at),
                     *struct.unpack_from("<QQ", self._map, layout + 2))

    def episode(self, name: str, keys: tuple[str, ...]) -> tuple[dict[str, np.ndarray], dict[str, str]]:
        if not self.supported:
            raise Unsupported("superblock version or address size")
        address = self._root_links().get(name.encode())
        if address is None:
            raise Unsupported(f"/{name} is not a hard link of the root group")
        messages = self._messages(address)
        children = self._children(messages)
        attrs = {}
        for kind, offset, _ in messages:
            if kind == ATTRIBUTE:
                attr, value = self._attribute(offset)
                if value is not None:
                    attrs[attr.decode()] = value
        arrays = {}
        for key in keys:
            child = children.get(key.encode())
            if child is None:
                raise Unsupported(f"/{name} has no {key}")
            arrays[key] = self._array(key.encode(), child, name)
        return arrays, attrs
