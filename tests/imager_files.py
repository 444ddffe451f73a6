"""Writers of Varian .hnd / .hnc / .xim files and of the vendors' geometry files, from the
published layouts (cbctcal/importers/varian.py's docstring, docs/INTEROP.md): test inputs only.
RTK's readers are the independent check of what these write."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

HEADER_FMT = struct.Struct("<32sI4sI8s8s16sI16sI16sIIId16sIII4s40d")
DOUBLES = ("gantry_rtn", "sad", "sfd", "coll_x1", "coll_x2", "coll_y1", "coll_y2", "coll_rtn", "field_x", "field_y",
           "blade_x1", "blade_x2", "blade_y1", "blade_y2", "idu_pos_lng", "idu_pos_lat", "idu_pos_vrt", "idu_pos_rtn",
           "patient_support_angle", "table_top_eccentric_angle", "couch_vrt", "couch_lng", "couch_lat",
           "idu_resolution_x", "idu_resolution_y", "image_resolution_x", "image_resolution_y", "energy", "dose_rate",
           "xray_kv", "xray_ma", "meterset_exposure", "acq_adjustment", "ct_projection_angle", "ct_norm_chamber",
           "gating_time_tag", "gating_4d_x", "gating_4d_y", "gating_4d_z", "gating_4d_time")


def varian_header(nx: int, ny: int, *, angle: float = 0.0, pitch=(0.388, 0.388), file_length: int = 0,
                  file_type: bytes = b"VARIAN_TEST", **doubles) -> bytes:
    vals = dict.fromkeys(DOUBLES, 0.0)
    vals.update(ct_projection_angle=angle, idu_resolution_x=pitch[0], idu_resolution_y=pitch[1], sad=1000.0,
                sfd=1500.0, **doubles)
    return HEADER_FMT.pack(file_type, file_length, b"", 0, b"20260101", b"120000", b"PHANTOM", 1, b"S", 2, b"L", 3,
                           nx, ny, 0.0, b"CBCT", 0, 0, 0, b"", *[float(vals[k]) for k in DOUBLES])


def compress(img: np.ndarray) -> tuple[bytes, bytes, bytes]:
    """(lookup table, first row + 1 as uint32, differences): Varian's predictive coding, each
    difference in the fewest of 1, 2, 4 bytes; the lookup table has one code per four pixels
    after the first row + 1, the last unused code padded with a 1-byte 0."""
    a = np.asarray(img, np.int64) & 0xFFFFFFFF
    ny, nx = a.shape
    p = a.ravel()
    k = np.arange(nx + 1, p.size)
    pred = (p[k - 1] + p[k - nx] - p[k - nx - 1])
    d = ((p[k] - pred + (1 << 31)) % (1 << 32)) - (1 << 31)  # signed, modulo 2^32
    nlut = -(-d.size // 4)
    codes = np.zeros(4 * nlut, np.uint8)
    codes[:d.size] = np.where(np.abs(d) < 128, 0, np.where((d >= -32768) & (d < 32768), 1, 2))
    vals = np.zeros(4 * nlut, np.int64)
    vals[:d.size] = d
    width = np.array([1, 2, 4], np.int64)[codes]  # each difference's bytes, little-endian, two's complement
    b4 = (vals.astype("<i8") & 0xFFFFFFFF).astype("<u4").view(np.uint8).reshape(-1, 4)
    body = b4[np.arange(4)[None, :] < width[:, None]].tobytes()
    c4 = codes.reshape(-1, 4).astype(np.uint8)
    lut = (c4[:, 0] | (c4[:, 1] << 2) | (c4[:, 2] << 4) | (c4[:, 3] << 6)).astype(np.uint8)
    return lut.tobytes(), p[:nx + 1].astype("<u4").tobytes(), body


def write_hnd(path: Path, img: np.ndarray, **header) -> Path:
    ny, nx = img.shape
    lut, seed, body = compress(img)
    h = varian_header(nx, ny, **header)
    Path(path).write_bytes(h + bytes(1024 - len(h)) + lut + seed + body)
    return Path(path)


def write_hnc(path: Path, img: np.ndarray, **header) -> Path:
    ny, nx = img.shape
    h = varian_header(nx, ny, **header)
    Path(path).write_bytes(h + bytes(512 - len(h)) + np.asarray(img, "<u2").tobytes())
    return Path(path)


def xim_property(name: str, value) -> bytes:
    nb = name.encode()
    head = struct.pack("<i", len(nb)) + nb
    if isinstance(value, str):
        v = value.encode()
        return head + struct.pack("<ii", 2, len(v)) + v
    if isinstance(value, (list, tuple)):
        return head + struct.pack("<ii", 4, 8 * len(value)) + struct.pack(f"<{len(value)}d", *value)
    if isinstance(value, int):
        return head + struct.pack("<ii", 0, value)
    return head + struct.pack("<id", 1, float(value))


def write_xim(path: Path, img: np.ndarray | None, *, compressed: bool = True, bpp: int = 4,
              properties: dict | None = None, histogram=(3, 1, 4)) -> Path:
    """A XIM file; ``img`` None writes an empty (0 x 0) frame."""
    ny, nx = (0, 0) if img is None else img.shape
    out = b"VMS.XI\0\0" + struct.pack("<6i", 1, nx, ny, 8 * bpp, bpp, int(compressed))
    if compressed:
        if img is None:
            lut, seed, body = b"", b"", b""
        else:
            lut, seed, body = compress(img)
        out += struct.pack("<i", len(lut)) + lut + struct.pack("<i", len(seed) + len(body)) + seed + body
        out += struct.pack("<i", 4 * nx * ny)
    else:
        pix = b"" if img is None else np.asarray(img, f"<u{bpp}").tobytes()
        out += struct.pack("<i", len(pix)) + pix
    out += struct.pack("<i", len(histogram)) + struct.pack(f"<{len(histogram)}i", *histogram)
    props = {"PixelWidth": 0.0388, "PixelHeight": 0.0388, **(properties or {})}
    out += struct.pack("<i", len(props)) + b"".join(xim_property(k, v) for k, v in props.items())
    Path(path).write_bytes(out)
    return Path(path)


def sample_counts(ny: int, nx: int, seed: int = 0, hi: int = 70000) -> np.ndarray:
    """Counts with every difference width: smooth ramps, noise, and jumps of 2^16 and more."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[:ny, :nx]
    img = 20000 + 30 * x + 50 * y + rng.integers(0, 40, (ny, nx))
    img[ny // 3, :] += 200  # 2-byte differences
    img[:, nx // 2] = rng.integers(0, hi, ny)  # 4-byte differences
    img[0, 0] = 4_000_000_000  # near the top of uint32: wraps modulo 2^32 in the prediction
    return img.astype(np.int64)


def write_his(path: Path, frames: np.ndarray, *, extra: bytes = b"") -> Path:
    """A HIS file (docs/INTEROP.md): 68-byte file header, a 32-byte image header, then the uint16
    frames ((rows, cols) or (n, rows, cols)) and ``extra`` bytes after the last one."""
    a = np.asarray(frames)
    a = a[None] if a.ndim == 2 else a
    n, ny, nx = a.shape
    h = bytearray(100)
    for off, v in ((0, 0x7000), (2, 68), (10, 32), (16, ny - 1), (18, nx - 1), (20, n), (32, 4)):
        h[off:off + 2] = int(v).to_bytes(2, "little")
    Path(path).write_bytes(bytes(h) + a.astype("<u2").tobytes() + extra)
    return Path(path)


def write_dicom(path: Path, frames: np.ndarray, *, spacing=(0.4, 0.39), **attrs) -> Path:
    """A DICOM RT Image (explicit VR little endian) of uint16 frames ((rows, cols) or (n, rows,
    cols): NumberOfFrames then), pitch ``spacing`` (u, v) mm; ``attrs`` set as given (they may
    override NumberOfFrames). Needs pydicom."""
    from pydicom.dataset import FileDataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.481.1"  # RT Image Storage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = FileDataset(str(path), {}, file_meta=meta, preamble=b"\0" * 128)
    ds.SOPClassUID, ds.SOPInstanceUID, ds.Modality = meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID, "RTIMAGE"
    a = np.asarray(frames, np.uint16)
    nf, ds.Rows, ds.Columns = (a.shape if a.ndim == 3 else (1, *a.shape))
    if a.ndim == 3:
        ds.NumberOfFrames = nf
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 16, 16, 15, 0
    ds.ImagePlanePixelSpacing = [spacing[1], spacing[0]]  # (row, column) spacing
    for k, v in attrs.items():
        setattr(ds, k, v)
    ds.PixelData = a.tobytes()
    ds.save_as(path, enforce_file_format=True)
    return Path(path)
