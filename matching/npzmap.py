"""The arrays of an uncompressed .npz (`np.savez`) as read-only views of one memory map of the file, so that every
process mapping the file reads the same page-cache pages instead of holding its own copy."""

import mmap
import struct
import zipfile
import zlib
from pathlib import Path

import numpy as np


def map_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Name -> read-only array viewing the file's bytes; ValueError (or zipfile's, OSError) when the file is not an
    uncompressed npz of plain arrays or a member fails its CRC (as `np.load` would: never trusted half-read)."""
    arrays = {}
    with open(path, "rb") as f, zipfile.ZipFile(f) as z:
        pages = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        for info in z.infolist():
            if info.compress_type != zipfile.ZIP_STORED:
                raise ValueError(f"{info.filename} is compressed")
            f.seek(info.header_offset)
            local = f.read(30)  # the local header: its name and extra field lengths can differ from the directory's
            if len(local) < 30 or local[:4] != b"PK\x03\x04":
                raise ValueError(f"{info.filename}: no local header")
            start = info.header_offset + 30 + sum(struct.unpack("<HH", local[26:30]))
            f.seek(start)
            version = np.lib.format.read_magic(f)
            read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                np.lib.format.read_array_header_2_0
            shape, fortran, dtype = read_header(f)
            count = int(np.prod(shape))
            if dtype.hasobject or f.tell() + count * dtype.itemsize != start + info.file_size:
                raise ValueError(f"{info.filename}: not a plain array of its stored size")
            if zlib.crc32(memoryview(pages)[start:start + info.file_size]) != info.CRC:
                raise ValueError(f"{info.filename}: CRC mismatch")
            array = np.frombuffer(pages, dtype, count, f.tell()).reshape(shape, order="F" if fortran else "C")
            arrays[info.filename.removesuffix(".npy")] = array
    return arrays
