"""Point clouds: .pcd and .ply read and written by our own code (importing open3d costs about
340 MiB of resident memory), and the checks every cloud input shares (finite points, range)."""
from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np

from ..errors import InputError
from .depth import MAX_RANGE_M
from .files import MAX_CLOUD_BYTES, atomic_write_bytes, read_bytes_limited

CLOUD_SUFFIXES = (".pcd", ".ply")


def is_cloud_path(path: str | Path) -> bool:
    return Path(path).suffix.lower() in CLOUD_SUFFIXES


def finite_points(value, where: str, max_points: int | None = None) -> np.ndarray:
    """Points (N,3) as float64 with the NaN/inf rows dropped, from an array or nested lists of
    numbers (bools and strings refused); a one-line InputError naming `where` for a wrong shape,
    more than `max_points` rows, or no finite point. The one check CLI, API and service share."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "fiu":
            raise InputError(f"{where}: expected numbers [[x,y,z], ...], got an array of {value.dtype}")
    elif not isinstance(value, (list, tuple)):
        raise InputError(f"{where}: expected a list of [x,y,z] points")
    if max_points is not None and len(value) > max_points:
        raise InputError(f"{where}: {len(value)} points, over the limit of {max_points}")
    if not isinstance(value, np.ndarray) and all(isinstance(row, (list, tuple)) for row in value):
        # numpy would read "1" as 1.0 and true as 1.0: only numbers are points.
        other = {t for t in set(map(type, itertools.chain.from_iterable(value)))
                 if t is bool or not issubclass(t, (int, float, np.integer, np.floating))}
        if other:
            names = sorted({str: "strings", bool: "true/false", type(None): "null", list: "arrays",
                            tuple: "arrays", dict: "objects"}.get(t, t.__name__) for t in other)
            raise InputError(f"{where}: expected numbers [[x,y,z], ...], got {', '.join(names)}")
    try:
        points = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"{where}: expected numbers [[x,y,z], ...]") from None
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        raise InputError(f"{where}: expected shape (N,3) with N >= 1, got {points.shape}")
    keep = np.all(np.isfinite(points), axis=1)
    if not np.any(keep):
        raise InputError(f"{where}: every point is NaN or infinite")
    return points if keep.all() else points[keep]


def check_cloud_scale(points_camera: np.ndarray, where: str) -> None:
    """A camera-frame cloud (N,3) must be in metres: a tabletop camera sees things within 10 m
    (the depth images' plausibility check, for clouds). A cloud in millimetres would otherwise
    give no objects, silently. A coordinate beyond MAX_RANGE_M is corrupt data, not a measurement."""
    far = np.abs(points_camera).max(axis=1)
    if len(far) and far.max() > MAX_RANGE_M:
        i = int(np.argmax(far))
        raise InputError(f"{where}: point {i} at {far[i]:.3g} m from the camera is beyond any depth camera's range "
                         f"({MAX_RANGE_M:g} m); is the cloud corrupt, or not in metres?")
    median = float(np.median(np.linalg.norm(points_camera, axis=1)))
    extent = float(np.linalg.norm(points_camera.max(axis=0) - points_camera.min(axis=0)))
    if median > 10.0:
        raise InputError(f"{where}: median distance from the camera {median:.4g} is implausible in metres; "
                         "is the cloud in millimetres? (points must be in metres, camera frame)")
    if extent < 1e-3 and len(points_camera) > 1:
        raise InputError(f"{where}: the cloud spans {extent:.3g} m; is it in metres? (points must be in "
                         "metres, camera frame)")


# Point clouds are read and written by our own code, not Open3D: importing open3d costs about
# 340 MiB of resident memory, which the grasp-stage memory budget (< 1 GiB with torch) cannot hold.
_PCD_DTYPES = {("F", 4): "<f4", ("F", 8): "<f8",
               ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4", ("U", 8): "<u8",
               ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}
_PLY_DTYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
               "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
               "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
               "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}
_NORMAL_NAMES = (("normal_x", "normal_y", "normal_z"), ("nx", "ny", "nz"))
_COLOR_NAMES = (("r", "g", "b"), ("red", "green", "blue"))


def _split_header(data: bytes, last_key: bytes, p: Path, kind: str) -> tuple[list[list[str]], bytes]:
    """Header lines (as token lists, comments dropped) up to and including the one starting with
    `last_key`, and the bytes after it."""
    lines, pos = [], 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0:
            raise InputError(f"{p}: not a {kind} file (no '{last_key.decode()}' header line)")
        line = data[pos:end].strip()
        pos = end + 1
        if not line or line.startswith(b"#") or line.startswith(b"comment") or line.startswith(b"obj_info"):
            continue
        try:
            tokens = line.decode("ascii").split()
        except UnicodeDecodeError:
            raise InputError(f"{p}: not a {kind} file (binary data before the '{last_key.decode()}' line)") from None
        lines.append(tokens)
        if line.split()[0] == last_key:
            return lines, data[pos:]
        if len(lines) > 1000:
            raise InputError(f"{p}: not a {kind} file (no '{last_key.decode()}' header line)")


def _ascii_table(body: bytes, rows: int, cols: int, p: Path) -> np.ndarray:
    """(rows, cols) float64 from whitespace-separated numbers; 'nan'/'inf' allowed."""
    try:
        values = np.array(body.decode("ascii").split()[: rows * cols], dtype=np.float64)
    except (UnicodeDecodeError, ValueError):
        raise InputError(f"{p}: ASCII data holds something that is not a number") from None
    if values.size != rows * cols:
        raise InputError(f"{p}: ASCII data ends early: {values.size} values for {rows} points x {cols} columns")
    return values.reshape(rows, cols)


def _pick(columns: dict, names_sets) -> np.ndarray | None:
    for names in names_sets:
        if all(n in columns for n in names):
            return np.stack([columns[n] for n in names], axis=1)
    return None


def _colors_from_channels(rgb: np.ndarray | None, integer: bool) -> np.ndarray | None:
    """Separate colour channels to [0,1]: integers are 0..255; floats already in [0,1] unless larger."""
    if rgb is None:
        return None
    rgb = rgb.astype(np.float64)
    if integer or (rgb.size and np.nanmax(rgb) > 1.0):
        rgb = rgb / 255.0
    return rgb


def _read_pcd(p: Path, data: bytes) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """PCD v0.7 (and 0.6): FIELDS/SIZE/TYPE/COUNT/WIDTH/HEIGHT/POINTS/DATA, ascii or binary data.
    Reads x y z, normal_x normal_y normal_z, packed rgb/rgba or r g b; other fields are skipped."""
    lines, body = _split_header(data, b"DATA", p, "PCD")
    header = {t[0].upper(): t[1:] for t in lines}
    if len(header) != len(lines):  # a second FIELDS or POINTS line: which one holds is anyone's guess
        twice = sorted({t[0].upper() for t in lines if sum(u[0].upper() == t[0].upper() for u in lines) > 1})
        raise InputError(f"{p}: PCD header repeats the {', '.join(twice)} line")
    fields = header.get("FIELDS")
    if not fields:
        raise InputError(f"{p}: PCD header has no FIELDS line")
    if len(set(fields)) != len(fields):
        raise InputError(f"{p}: PCD FIELDS name a field twice ({' '.join(fields)})")
    nf = len(fields)
    try:
        sizes = [int(s) for s in header.get("SIZE", [])]
        types = [t.upper() for t in header.get("TYPE", [])]
        counts = [int(c) for c in header.get("COUNT", ["1"] * nf)]
        width = int(header.get("WIDTH", ["0"])[0])
        height = int(header.get("HEIGHT", ["1"])[0])
        n = int(header["POINTS"][0]) if "POINTS" in header else width * height
    except (ValueError, IndexError):
        raise InputError(f"{p}: PCD header has a SIZE/COUNT/WIDTH/HEIGHT/POINTS value that is not an integer") from None
    if not (len(sizes) == len(types) == len(counts) == nf):
        raise InputError(f"{p}: PCD header lists {nf} FIELDS but {len(sizes)} SIZE, {len(types)} TYPE and "
                         f"{len(counts)} COUNT values")
    for name, size, typ in zip(fields, sizes, types):
        if (typ, size) not in _PCD_DTYPES:
            raise InputError(f"{p}: PCD field '{name}' has unsupported TYPE {typ} with SIZE {size}")
    if n < 0 or width < 0 or height < 0 or min(counts) < 1:
        raise InputError(f"{p}: PCD header has a negative POINTS, WIDTH or HEIGHT, or a COUNT below 1")
    if n > len(body):  # each point takes a byte at least: a count no file of this size holds
        raise InputError(f"{p}: PCD header says {n} points, more than its {len(body)} bytes of data can hold")
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    if mode == "binary_compressed":
        raise InputError(f"{p}: PCD 'DATA binary_compressed' (LZF) is not supported; re-save it as "
                         "'DATA binary' (e.g. pcl_convert_pcd_ascii_binary in.pcd out.pcd 1)")
    if mode not in ("ascii", "binary"):
        raise InputError(f"{p}: PCD DATA must be ascii or binary, got {mode!r}")
    if "x" not in fields or "y" not in fields or "z" not in fields:
        raise InputError(f"{p}: PCD FIELDS {' '.join(fields)} lack x, y and z")
    packed = next((f for f in ("rgb", "rgba") if f in fields), None)
    wanted = [f for f in ("x", "y", "z", "normal_x", "normal_y", "normal_z", "r", "g", "b") if f in fields]
    k = {f: fields.index(f) for f in wanted + ([packed] if packed else [])}
    columns: dict[str, np.ndarray] = {}
    if mode == "binary":
        # Each point is one record of sum(SIZE * COUNT) bytes; a field's bytes start after those before it.
        offsets = np.concatenate([[0], np.cumsum(np.multiply(sizes, counts))])
        rec = int(offsets[-1])
        if len(body) < n * rec:
            raise InputError(f"{p}: PCD binary data is truncated: {len(body)} bytes for {n} points of {rec} bytes")
        names = list(k)
        formats = [_PCD_DTYPES[(types[k[f]], sizes[k[f]])] for f in names]
        if packed:
            if sizes[k[packed]] != 4:
                raise InputError(f"{p}: PCD field '{packed}' must have SIZE 4 (packed 8-bit channels)")
            formats[names.index(packed)] = "<u4"  # the float's bits are the packed channels
        table = np.frombuffer(body, dtype=np.dtype({"names": names, "formats": formats,
                                                      "offsets": [int(offsets[k[f]]) for f in names],
                                                      "itemsize": rec}), count=n)
        for f in names:
            columns[f] = table[f]
    else:
        starts = np.concatenate([[0], np.cumsum(counts)])
        table = _ascii_table(body, n, int(starts[-1]), p)
        for f in k:
            columns[f] = table[:, starts[k[f]]]
        if packed:
            v = columns[packed]
            if types[k[packed]] == "F":  # the float's bit pattern, as PCL writes it
                columns[packed] = v.astype(np.float32).view(np.uint32)
            else:
                columns[packed] = (np.nan_to_num(v).astype(np.int64) & 0xFFFFFFFF).astype(np.uint32)
    points = np.stack([columns["x"], columns["y"], columns["z"]], axis=1).astype(np.float64)
    normals = _pick(columns, _NORMAL_NAMES[:1])
    if packed:
        bits = columns[packed].astype(np.uint32)
        colors = np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF], axis=1) / 255.0
    else:
        colors = _colors_from_channels(_pick(columns, _COLOR_NAMES[:1]),
                                       all(types[k[c]] != "F" for c in "rgb" if c in k))
    return points, colors, (normals.astype(np.float64) if normals is not None else None)


def _read_ply(p: Path, data: bytes) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """PLY (ascii, binary little/big endian): the vertex element's x y z, nx ny nz (or
    normal_x ...), red green blue (or r g b). Faces and other elements are ignored."""
    if not data.startswith(b"ply"):
        raise InputError(f"{p}: not a PLY file (does not start with 'ply')")
    lines, body = _split_header(data, b"end_header", p, "PLY")
    fmt = next((t for t in lines if t[0] == "format"), None)
    if fmt is None or len(fmt) < 2 or fmt[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise InputError(f"{p}: PLY header has no valid 'format' line")
    mode = fmt[1]
    elements: list[tuple[str, int, list]] = []  # (name, count, [(prop name, dtype or None for lists)])
    for t in lines:
        try:
            if t[0] == "element":
                count = int(t[2])
                if not 0 <= count <= len(body):  # each item takes a byte at least
                    raise InputError(f"{p}: PLY element '{t[1]}' has count {count}: negative, or more items "
                                     f"than its {len(body)} bytes of data can hold")
                if any(e[0] == t[1] for e in elements):
                    raise InputError(f"{p}: PLY header has two '{t[1]}' elements")
                elements.append((t[1], count, []))
            elif t[0] == "property":
                if not elements:
                    raise InputError(f"{p}: PLY 'property' line before any 'element'")
                if t[1] == "list":
                    prop = (t[4], None)
                elif t[1] in _PLY_DTYPES:
                    prop = (t[2], _PLY_DTYPES[t[1]])
                else:
                    raise InputError(f"{p}: PLY property '{t[2]}' has unknown type '{t[1]}'")
                if any(q[0] == prop[0] for q in elements[-1][2]):
                    raise InputError(f"{p}: PLY element '{elements[-1][0]}' has two '{prop[0]}' properties")
                elements[-1][2].append(prop)
        except InputError:  # an InputError is a ValueError: keep its own message
            raise
        except (IndexError, ValueError):
            raise InputError(f"{p}: malformed PLY header line {' '.join(t)!r}") from None
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise InputError(f"{p}: PLY file has no 'vertex' element")
    vi = names.index("vertex")
    _, n, props = elements[vi]
    pnames = [q[0] for q in props]
    if any(dt is None for _, dt in props):
        raise InputError(f"{p}: PLY vertex element with a list property is not supported")
    if not all(c in pnames for c in "xyz"):
        raise InputError(f"{p}: PLY vertex element lacks x, y and z")
    if mode == "ascii":
        # One line per element item: skip the items of the elements before the vertices.
        skip = sum(e[1] for e in elements[:vi])
        rows = body.split(b"\n", skip + n)
        block = b"\n".join(rows[skip: skip + n])
        table = _ascii_table(block, n, len(props), p)
        columns = {name: table[:, j] for j, name in enumerate(pnames)}
    else:
        end = "<" if mode == "binary_little_endian" else ">"
        skip = 0
        for name, count, eprops in elements[:vi]:
            if any(dt is None for _, dt in eprops):
                raise InputError(f"{p}: PLY element '{name}' with a list property before the vertices is not supported")
            skip += count * sum(np.dtype(dt).itemsize for _, dt in eprops)
        dtype = np.dtype([(name, end + dt) for name, dt in props])
        if len(body) < skip + n * dtype.itemsize:
            raise InputError(f"{p}: PLY binary data is truncated")
        table = np.frombuffer(body, dtype=dtype, count=n, offset=skip)
        columns = {name: table[name] for name in pnames}
    dtypes = dict(props)
    points = np.stack([columns["x"], columns["y"], columns["z"]], axis=1).astype(np.float64)
    normals = _pick(columns, _NORMAL_NAMES[::-1])
    rgb_names = next((c for c in _COLOR_NAMES[::-1] if all(n_ in columns for n_ in c)), None)
    colors = None
    if rgb_names is not None:
        colors = _colors_from_channels(_pick(columns, [rgb_names]),
                                       all(not dtypes[c].startswith("f") for c in rgb_names))
    return points, colors, (normals.astype(np.float64) if normals is not None else None)


def read_cloud(path: str | Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """Read a .pcd or .ply cloud: points (N,3) float64 metres, colours (N,3) in [0,1] or None,
    normals (N,3) or None. Points with NaN/inf coordinates are dropped (with their colours and
    normals); a cloud with no finite point is an error.

    PCD: v0.7/0.6 headers, DATA ascii or binary (not binary_compressed), fields x y z, optional
    normal_x normal_y normal_z, packed rgb/rgba or separate r g b; other fields are skipped.
    PLY: ascii or binary, the vertex element's x y z, nx ny nz, red green blue.
    """
    p = Path(path)
    if p.suffix.lower() not in CLOUD_SUFFIXES:
        raise InputError(f"{p}: unsupported point cloud type '{p.suffix}' (use .pcd or .ply)")
    data = read_bytes_limited(p, MAX_CLOUD_BYTES, "point cloud file")
    points, colors, normals = (_read_pcd if p.suffix.lower() == ".pcd" else _read_ply)(p, data)
    if points.shape[0] == 0:
        raise InputError(f"{p}: no points could be read")
    keep = np.all(np.isfinite(points), axis=1)
    if normals is not None:
        # A point with a NaN normal keeps its position, but then nobody has normals: re-estimate.
        if not np.all(np.isfinite(normals[keep])):
            normals = None
    if not np.any(keep):
        raise InputError(f"{p}: every point is NaN or infinite")
    points = points[keep]
    colors = colors[keep] if colors is not None else None
    normals = normals[keep] if normals is not None else None
    return points, colors, normals


def _cloud_array(a, name: str, n: int) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.shape != (n, 3):
        raise InputError(f"{name}: expected shape ({n},3), got {a.shape}")
    return a


def write_cloud(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None,
                normals: np.ndarray | None = None) -> Path:
    """Write points (N,3) metres, optional colours (N,3) in [0,1] and normals (N,3) as .pcd/.ply.

    PCD: binary, fields x y z [rgb] [normal_x normal_y normal_z] as float32 (rgb packed, PCL's
    convention), which PCL (and GPD) load as PointXYZ/PointXYZRGBNormal. PLY: binary little
    endian, double x y z [nx ny nz], uchar red green blue. Written atomically.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix not in CLOUD_SUFFIXES:
        raise InputError(f"{p}: unsupported point cloud type '{p.suffix}' (use .pcd or .ply)")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise InputError(f"points: expected shape (N,3), got {points.shape}")
    n = len(points)
    rgb8 = None
    if colors is not None:
        rgb8 = np.clip(np.round(np.nan_to_num(_cloud_array(colors, "colors", n)) * 255.0), 0, 255).astype(np.uint8)
    if normals is not None:
        normals = _cloud_array(normals, "normals", n)
    if suffix == ".pcd":
        fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
        fields += [("rgb", "<u4")] if rgb8 is not None else []
        fields += [("normal_x", "<f4"), ("normal_y", "<f4"), ("normal_z", "<f4")] if normals is not None else []
        rec = np.empty(n, dtype=np.dtype(fields))
        for j, c in enumerate("xyz"):
            rec[c] = points[:, j]
        if rgb8 is not None:
            rec["rgb"] = (rgb8[:, 0].astype(np.uint32) << 16) | (rgb8[:, 1].astype(np.uint32) << 8) | rgb8[:, 2]
        if normals is not None:
            for j, c in enumerate(("normal_x", "normal_y", "normal_z")):
                rec[c] = normals[:, j]
        k = len(fields)
        header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\n"
                  f"FIELDS {' '.join(f for f, _ in fields)}\nSIZE {' '.join(['4'] * k)}\n"
                  f"TYPE {' '.join(['F'] * k)}\nCOUNT {' '.join(['1'] * k)}\n"
                  f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    else:
        fields = [("x", "<f8"), ("y", "<f8"), ("z", "<f8")]
        fields += [("nx", "<f8"), ("ny", "<f8"), ("nz", "<f8")] if normals is not None else []
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")] if rgb8 is not None else []
        rec = np.empty(n, dtype=np.dtype(fields))
        for j, c in enumerate("xyz"):
            rec[c] = points[:, j]
        if normals is not None:
            for j, c in enumerate(("nx", "ny", "nz")):
                rec[c] = normals[:, j]
        if rgb8 is not None:
            for j, c in enumerate(("red", "green", "blue")):
                rec[c] = rgb8[:, j]
        ply_type = {"<f8": "double", "u1": "uchar"}
        header = ("ply\nformat binary_little_endian 1.0\ncomment written by mrgpd\n"
                  f"element vertex {n}\n"
                  + "".join(f"property {ply_type[t]} {f}\n" for f, t in fields) + "end_header\n")
    p.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(p, header.encode("ascii") + rec.tobytes())
    return p
