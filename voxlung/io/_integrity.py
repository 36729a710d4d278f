"""File integrity checks that SimpleITK does not make (private to :mod:`voxlung.io.images`).

* **NIfTI** (``.nii``, ``.nii.gz``): ITK's NIfTI reader fills voxels missing from a truncated
  file with zeros and turns NaN/inf into 0. :func:`nifti_check` reads the header itself, reads
  a gzip stream to its end (so a cut stream or a CRC mismatch is detected), compares the data
  size with ``vox_offset + voxels × bytes``, and returns the raw voxel values when they are
  floating point, so that non-finite values can be reported (and restored) as in other
  formats.
* **MetaImage** (``.mha``, ``.mhd``): ITK reports a truncated file as "No such file or
  directory"; :func:`metaimage_diagnosis` says what is wrong instead.
"""

from __future__ import annotations

import gzip
import struct
import zlib
from pathlib import Path

import numpy as np

from voxlung.errors import TruncatedFileError

# NIfTI datatype code -> numpy dtype (byte order added from the header)
_NIFTI_DTYPES = {2: "u1", 4: "i2", 8: "i4", 16: "f4", 32: "c8", 64: "f8", 128: "u1",
                 256: "i1", 512: "u2", 768: "u4", 1024: "i8", 1280: "u8", 1792: "c16",
                 2304: "u1"}


def _parse_nifti_header(head: bytes) -> dict | None:
    """Dims, dtype code, bitpix, vox_offset and byte order, or None if not NIfTI-1/2."""
    for endian in "<>":
        if len(head) >= 348 and struct.unpack(endian + "i", head[:4])[0] == 348:
            dim = struct.unpack(endian + "8h", head[40:56])
            datatype, bitpix = struct.unpack(endian + "hh", head[70:74])
            vox_offset = struct.unpack(endian + "f", head[108:112])[0]
            return {"version": 1, "endian": endian, "dim": dim, "datatype": datatype,
                    "bitpix": bitpix, "vox_offset": int(vox_offset), "header_bytes": 348}
        if len(head) >= 540 and struct.unpack(endian + "i", head[:4])[0] == 540:
            datatype, bitpix = struct.unpack(endian + "hh", head[12:16])
            dim = struct.unpack(endian + "8q", head[16:80])
            vox_offset = struct.unpack(endian + "q", head[168:176])[0]
            return {"version": 2, "endian": endian, "dim": dim, "datatype": datatype,
                    "bitpix": bitpix, "vox_offset": int(vox_offset), "header_bytes": 540}
    return None


def _read_gzip_fully(path: Path, keep) -> tuple[int, bytes]:
    """Decompress the whole stream (the gzip module checks CRC and length at its end);
    return ``(uncompressed size, data)`` where ``data`` is everything if
    ``keep(first_chunk)`` is true, else only the first chunk (saves memory for integer
    images, whose voxels need no check)."""
    chunks, size, keep_all = [], 0, None
    try:
        with gzip.open(path, "rb") as f:
            while True:
                b = f.read(1 << 22)
                if not b:
                    break
                size += len(b)
                if keep_all is None:
                    keep_all = bool(keep(b))
                    chunks.append(b)
                elif keep_all:
                    chunks.append(b)
    except EOFError:
        raise TruncatedFileError(
            f"{path}: the file is truncated: its gzip stream ends before the end-of-stream "
            "marker (an interrupted copy or download?); copy the file again") from None
    except gzip.BadGzipFile as exc:
        raise TruncatedFileError(
            f"{path}: the file is damaged or truncated: {exc} (the gzip check of the "
            "uncompressed data fails); copy the file again") from None
    except zlib.error as exc:
        raise TruncatedFileError(f"{path}: the file is damaged: its gzip data cannot be "
                                 f"decompressed ({exc}); copy the file again") from None
    return size, b"".join(chunks)


def _is_float_nifti(head: bytes) -> bool:
    hdr = _parse_nifti_header(head)
    return hdr is not None and _NIFTI_DTYPES.get(int(hdr["datatype"]), "u")[0] == "f"


def nifti_check(path: Path) -> tuple[dict, np.ndarray | None] | None:
    """Check a single-file NIfTI for truncation; return ``(header, raw)`` or None.

    ``raw`` holds the voxel values as stored (``[..., z, y, x]``, components slowest, before
    scaling) when they are floating point, else None. Returns None when the file is not a
    NIfTI-1/2 single file (SimpleITK then reports what it is).

    Raises
    ------
    TruncatedFileError
        A gzip stream cut short or failing its CRC, or fewer data bytes than the header
        promises.
    """
    gz = path.name.lower().endswith(".gz")
    if gz:
        with open(path, "rb") as f:
            magic = f.read(2)
        if magic != b"\x1f\x8b":
            return None
        size, data = _read_gzip_fully(path, _is_float_nifti)
        head = data[:540]
    else:
        size = path.stat().st_size
        with open(path, "rb") as f:
            head = f.read(540)
        data = None
    hdr = _parse_nifti_header(head)
    if hdr is None:
        return None
    ndim = hdr["dim"][0]
    if not 1 <= ndim <= 7:
        return None
    dims = [max(int(d), 1) for d in hdr["dim"][1:ndim + 1]]
    n_vox = int(np.prod(dims, dtype=np.int64))
    nbytes = n_vox * max(int(hdr["bitpix"]), 0) // 8
    offset = max(hdr["vox_offset"], hdr["header_bytes"])
    need = offset + nbytes
    if size < need:
        have = max(size - offset, 0)
        raise TruncatedFileError(
            f"{path}: the file is truncated: it holds {have} of the {nbytes} bytes of voxel "
            f"data its header promises ({100.0 * have / max(nbytes, 1):.1f} %; image size "
            f"{dims}); copy the file again")
    code = _NIFTI_DTYPES.get(int(hdr["datatype"]))
    if code is None or code[0] != "f":
        return hdr, None
    dtype = np.dtype(hdr["endian"] + code)
    shape = tuple(reversed(dims))
    if data is None:
        raw = np.memmap(path, dtype=dtype, mode="r", offset=offset, shape=shape)
    else:  # a float image: _read_gzip_fully kept all of it
        raw = np.frombuffer(data, dtype=dtype, count=n_vox, offset=offset).reshape(shape)
    return hdr, raw


# ------------------------------------------------------------------ MetaImage
_MET_SIZES = {"MET_CHAR": 1, "MET_UCHAR": 1, "MET_SHORT": 2, "MET_USHORT": 2, "MET_INT": 4,
              "MET_UINT": 4, "MET_LONG": 4, "MET_ULONG": 4, "MET_LONG_LONG": 8,
              "MET_ULONG_LONG": 8, "MET_FLOAT": 4, "MET_DOUBLE": 8}


def metaimage_diagnosis(path: Path) -> str | None:
    """Why a MetaImage file cannot be read (truncated data, missing data file, incomplete
    header), or None if no reason is found."""
    try:
        raw = path.read_bytes()
    except OSError:
        return None
    fields, pos = {}, 0
    lines = raw.split(b"\n")
    for line in lines:
        pos += len(line) + 1
        text = line.decode("latin-1").strip()
        if "=" not in text:
            if text:
                return None
            continue
        key, _, value = text.partition("=")
        fields[key.strip()] = value.strip()
        if key.strip() == "ElementDataFile":
            break
    else:
        missing = [k for k in ("NDims", "DimSize", "ElementType", "ElementDataFile")
                   if k not in fields]
        return (f"the MetaImage header is incomplete (no {', '.join(missing)}): the file is "
                "truncated or not a MetaImage; copy it again")
    try:
        dims = [int(v) for v in fields["DimSize"].split()]
        esize = _MET_SIZES[fields["ElementType"]]
        ncomp = int(fields.get("ElementNumberOfChannels", "1"))
    except (KeyError, ValueError):
        return "the MetaImage header lacks a valid DimSize or ElementType"
    nbytes = int(np.prod(dims, dtype=np.int64)) * esize * ncomp
    compressed = fields.get("CompressedData", "False").lower() == "true"
    where = fields["ElementDataFile"]
    if where.upper() == "LOCAL":
        have = len(raw) - pos
        source = "the file"
    else:
        target = path.parent / where
        if not target.is_file():
            return (f"its header names the data file {where!r}, which does not exist beside "
                    "it; keep the .mhd and its data file together")
        have = target.stat().st_size
        source = f"the data file {target.name}"
    if compressed:
        want = fields.get("CompressedDataSize")
        if want is not None and want.isdigit() and have < int(want):
            return (f"the file is truncated: {source} holds {have} of the {want} bytes of "
                    "compressed voxel data its header promises; copy it again")
        return (f"{source} holds compressed voxel data that cannot be decompressed (truncated "
                "or damaged); copy it again")
    if have < nbytes:
        return (f"the file is truncated: {source} holds {have} of the {nbytes} bytes of voxel "
                f"data its header promises ({100.0 * have / max(nbytes, 1):.1f} %; image size "
                f"{dims}); copy it again")
    return None


# ------------------------------------------------------------------ NRRD
_NRRD_SIZES = {"signed char": 1, "int8": 1, "int8_t": 1, "uchar": 1, "unsigned char": 1,
               "uint8": 1, "uint8_t": 1, "short": 2, "short int": 2, "signed short": 2,
               "int16": 2, "int16_t": 2, "ushort": 2, "unsigned short": 2, "uint16": 2,
               "uint16_t": 2, "int": 4, "signed int": 4, "int32": 4, "int32_t": 4, "uint": 4,
               "unsigned int": 4, "uint32": 4, "uint32_t": 4, "longlong": 8, "int64": 8,
               "int64_t": 8, "ulonglong": 8, "uint64": 8, "uint64_t": 8, "float": 4,
               "double": 8}


def nrrd_check(path: Path) -> None:
    """Check an attached-data NRRD (``.nrrd``) for truncation: a gzip stream read to its end
    (CRC), raw data against ``sizes × type size``. Detached headers are left to ITK.

    Raises
    ------
    TruncatedFileError
    """
    raw = path.read_bytes()
    if not raw.startswith(b"NRRD"):
        return
    end = raw.find(b"\n\n")
    if end < 0:
        raise TruncatedFileError(f"{path}: the file is truncated: its NRRD header has no end "
                                 "(no blank line before the data); copy the file again")
    fields = {}
    for line in raw[:end].decode("latin-1").splitlines()[1:]:
        if line.startswith("#") or ":" not in line:
            continue
        key, _, value = line.partition(":")
        fields[key.strip().lower()] = value.lstrip("=").strip()
    if "data file" in fields or "datafile" in fields:
        return
    data = raw[end + 2:]
    enc = fields.get("encoding", "raw").lower()
    if enc in ("gzip", "gz"):
        try:
            data = gzip.decompress(data)
        except EOFError:
            raise TruncatedFileError(
                f"{path}: the file is truncated: its gzip stream ends before the end-of-stream "
                "marker; copy the file again") from None
        except (gzip.BadGzipFile, zlib.error) as exc:
            raise TruncatedFileError(f"{path}: the file is damaged or truncated ({exc}); copy "
                                     "the file again") from None
    elif enc != "raw":
        return
    try:
        sizes = [int(v) for v in fields["sizes"].split()]
        esize = _NRRD_SIZES[fields["type"].lower()]
    except (KeyError, ValueError):
        return
    nbytes = int(np.prod(sizes, dtype=np.int64)) * esize
    if len(data) < nbytes:
        raise TruncatedFileError(
            f"{path}: the file is truncated: it holds {len(data)} of the {nbytes} bytes of "
            f"voxel data its header promises ({100.0 * len(data) / max(nbytes, 1):.1f} %; "
            f"image size {sizes}); copy the file again")
