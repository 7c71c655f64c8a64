"""A minimal reader of Blender .blend files (the 2.7x format), for checking blank.blend's settings.

A .blend file is a 12-byte header (``BLENDER``, pointer size ``_``/``-`` for 4/8 bytes, endianness
``v``/``V``, version digits), then blocks: a 4-byte code (``CA\\0\\0`` a camera, ``SC\\0\\0`` a
scene, ``OB\\0\\0`` an object, ``DNA1`` the struct catalogue, ``ENDB`` the end), the body size, the
old memory address, the index of the body's struct in the catalogue and a count. The ``DNA1``
block (``SDNA``) lists every field name, every type with its size, and every struct as (type,
[(field type, field name)]), from which the offset of each field follows by adding the sizes
(pointers take the pointer size, ``name[n]`` n times its type). Fields of nested structs are
read as ``outer.inner``.
"""

from __future__ import annotations

import re
import struct
from dataclasses import dataclass
from pathlib import Path

_SCALARS = {"char": "b", "uchar": "B", "short": "h", "ushort": "H", "int": "i", "float": "f", "double": "d",
            "int64_t": "q", "uint64_t": "Q"}


@dataclass
class Record:
    """One struct read from a block: field values by (dotted) name; pointers by :meth:`pointer`."""

    values: dict
    pointers: dict

    def __getitem__(self, name: str):
        return self.values[name]

    def pointer(self, name: str) -> int:
        return self.pointers[name]


class Blend:
    def __init__(self, data: bytes):
        if data[:7] != b"BLENDER":
            raise ValueError("not a .blend file")
        self.data = data
        self.ptr = 8 if data[7:8] == b"-" else 4
        self.end = "<" if data[8:9] == b"v" else ">"
        self.version = data[9:12].decode()
        self.blocks = []
        off = 12
        while off < len(data):
            code = data[off:off + 4]
            size = struct.unpack(self.end + "i", data[off + 4:off + 8])[0]
            sdna, count = struct.unpack(self.end + "ii", data[off + 8 + self.ptr:off + 16 + self.ptr])
            body = off + 16 + self.ptr
            self.blocks.append((code, sdna, count, body, size))
            off = body + size
            if code == b"ENDB":
                break
        self._read_dna(next(b for b in self.blocks if b[0] == b"DNA1")[3])

    def _read_dna(self, p: int) -> None:
        d, e = self.data, self.end

        def strings(p: int, tag: bytes) -> tuple[list[str], int]:
            assert d[p:p + 4] == tag, tag
            n = struct.unpack(e + "i", d[p + 4:p + 8])[0]
            p += 8
            out = []
            for _ in range(n):
                z = d.index(b"\0", p)
                out.append(d[p:z].decode())
                p = z + 1
            return out, (p + 3) & ~3

        assert d[p:p + 4] == b"SDNA"
        self.names, p = strings(p + 4, b"NAME")
        self.types, p = strings(p, b"TYPE")
        assert d[p:p + 4] == b"TLEN"
        self.tlen = struct.unpack(e + f"{len(self.types)}h", d[p + 4:p + 4 + 2 * len(self.types)])
        p = (p + 4 + 2 * len(self.types) + 3) & ~3
        assert d[p:p + 4] == b"STRC"
        n = struct.unpack(e + "i", d[p + 4:p + 8])[0]
        p += 8
        self.catalogue: list[tuple[str, list[tuple[str, str]]]] = []
        for _ in range(n):
            t, nf = struct.unpack(e + "hh", d[p:p + 4])
            p += 4
            fields = []
            for _ in range(nf):
                ft, fn = struct.unpack(e + "hh", d[p:p + 4])
                p += 4
                fields.append((self.types[ft], self.names[fn]))
            self.catalogue.append((self.types[t], fields))
        self.struct_fields = dict(self.catalogue)

    def _size(self, typ: str, name: str) -> int:
        size = self.ptr if name.startswith(("*", "(*")) else self.tlen[self.types.index(typ)]
        for n in re.findall(r"\[(\d+)\]", name):
            size *= int(n)
        return size

    def _read(self, sname: str, at: int, prefix: str, values: dict, pointers: dict) -> None:
        off = 0
        for typ, name in self.struct_fields[sname]:
            size = self._size(typ, name)
            base = re.sub(r"\[.*", "", name).lstrip("*(").rstrip(")")
            raw = self.data[at + off:at + off + size]
            if name.startswith(("*", "(*")):
                pointers[prefix + base] = int.from_bytes(raw, "little" if self.end == "<" else "big")
            elif typ == "char" and "[" in name:
                values[prefix + base] = raw.split(b"\0")[0]
            elif typ in _SCALARS:
                fmt = _SCALARS[typ]
                n = size // struct.calcsize(fmt)
                got = struct.unpack(self.end + fmt * n, raw)
                values[prefix + base] = got if n > 1 else got[0]
            elif typ in self.struct_fields and "[" not in name:
                self._read(typ, at + off, prefix + base + ".", values, pointers)
            off += size

    def structs(self, code: str, sname: str) -> list[Record]:
        """Every block with this code (``"CA"``, ``"SC"``, ``"OB"``) read as struct ``sname``."""
        tag = code.encode().ljust(4, b"\0")
        out = []
        for block_code, sdna, _count, body, _size in self.blocks:
            if block_code == tag:
                assert self.catalogue[sdna][0] == sname
                values: dict = {}
                pointers: dict = {}
                self._read(sname, body, "", values, pointers)
                out.append(Record(values, pointers))
        return out

    def struct(self, code: str, sname: str) -> Record:
        found = self.structs(code, sname)
        assert len(found) == 1, f"{len(found)} {sname} blocks"
        return found[0]


def read_blend(path: Path | str) -> Blend:
    return Blend(Path(path).read_bytes())
