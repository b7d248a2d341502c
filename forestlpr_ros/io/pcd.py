"""PCD (Point Cloud Library) files: reader and writer for ascii, binary and binary_compressed.

Real Wild-Places submaps are PCD v0.7 ``binary_compressed`` with fields ``rgb x y z``. The
reader keeps every field of the header (unknown ones included) in a structured array, drops
padding fields (named ``_``) and keeps ``count > 1`` fields as sub-arrays.

Layouts, as PCL writes and reads them (little-endian):

- ``ascii``: one point per line, the values of all fields (``count`` values each) in header
  order, separated by white space.
- ``binary``: ``POINTS`` records of ``sum(SIZE * COUNT)`` bytes each, fields in header order.
- ``binary_compressed``: two uint32 (compressed size, uncompressed size), then the LZF
  compressed data. Uncompressed, the data is column-major: all values of field 1 (``POINTS *
  COUNT`` values, point-major), then all of field 2, and so on. PCL leaves padding fields out of
  the compressed columns; a file whose uncompressed size says they are there is read too.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import lzf
import numpy as np

from forestlpr_ros.errors import BadPointCloud
from forestlpr_ros.io.atomic import atomic_write_bytes

logger = logging.getLogger(__name__)

ENCODINGS = ('ascii', 'binary', 'binary_compressed')
PADDING_FIELD = '_'
DEFAULT_VIEWPOINT = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
# A PCD header is a few hundred bytes; a file without a DATA line in its first 64 KiB is no PCD.
MAX_HEADER_BYTES = 65536
# (TYPE, SIZE) -> little-endian numpy dtype.
PCD_TYPES = {
    ('I', 1): '<i1',
    ('I', 2): '<i2',
    ('I', 4): '<i4',
    ('I', 8): '<i8',
    ('U', 1): '<u1',
    ('U', 2): '<u2',
    ('U', 4): '<u4',
    ('U', 8): '<u8',
    ('F', 4): '<f4',
    ('F', 8): '<f8',
}
NUMPY_KIND_TO_PCD = {'i': 'I', 'u': 'U', 'f': 'F', 'b': 'U'}


@dataclass(frozen=True)
class PcdField:
    """One FIELDS entry of a header: name, TYPE letter, SIZE in bytes and COUNT."""

    name: str
    type: str
    size: int
    count: int

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(PCD_TYPES[(self.type, self.size)])

    @property
    def nbytes(self) -> int:
        return self.size * self.count


@dataclass(frozen=True)
class PcdHeader:
    """A parsed PCD header. ``data_offset`` is the byte where the point data starts."""

    version: str
    fields: tuple[PcdField, ...]
    width: int
    height: int
    viewpoint: tuple[float, ...]
    points: int
    encoding: str
    data_offset: int


@dataclass(frozen=True, eq=False)
class PointCloud:
    """A PCD cloud as read from disk.

    ``points`` is a structured array of shape (POINTS,), one record per point in file order
    (row-major for organised clouds, ``height`` rows of ``width``), native-endian, with one field
    per non-padding header field; a ``count > 1`` field is a sub-array of shape (count,).
    Non-finite points (NaN placeholders of organised clouds) are kept here; ``xyz()`` drops them.
    ``viewpoint`` is the header's ``tx ty tz qw qx qy qz``.
    """

    points: np.ndarray
    width: int
    height: int
    viewpoint: tuple[float, ...] = DEFAULT_VIEWPOINT
    encoding: str = 'binary_compressed'
    version: str = '0.7'

    @property
    def fields(self) -> tuple[str, ...]:
        return tuple(self.points.dtype.names or ())

    @property
    def is_organised(self) -> bool:
        return self.height > 1

    def __len__(self) -> int:
        return int(self.points.shape[0])

    def xyz(self, *, finite_only: bool = True) -> np.ndarray:
        """The x, y, z fields as a (N, 3) float32 array (finite points only by default)."""
        return structured_to_xyz(self.points, finite_only=finite_only, source='PCD cloud')


def structured_to_xyz(
    points: np.ndarray, *, finite_only: bool = True, source: str = 'cloud'
) -> np.ndarray:
    """Pick x, y, z out of a structured array -> (N, 3) float32, rows with NaN/inf dropped."""
    names = points.dtype.names or ()
    missing = [axis for axis in ('x', 'y', 'z') if axis not in names]
    if missing:
        raise BadPointCloud(f'{source} has no field(s) {missing!r}; fields are {list(names)!r}')
    xyz = np.empty((points.size, 3), dtype=np.float32)
    flat = points.reshape(-1)
    for column, axis in enumerate(('x', 'y', 'z')):
        values = flat[axis]
        if values.ndim != 1:
            raise BadPointCloud(
                f'{source} field {axis!r} has count {values.shape[1:]!r}; expected count 1'
            )
        xyz[:, column] = values
    if finite_only:
        finite = np.isfinite(xyz).all(axis=1)
        if not finite.all():
            xyz = xyz[finite]
    return xyz


# --------------------------------------------------------------------------------------------
# Reading


def read_pcd(path: str | os.PathLike) -> PointCloud:
    """Read a PCD file (any of the three encodings) into a :class:`PointCloud`.

    Raises BadPointCloud for a missing/unreadable file, a bad header, an unknown encoding or
    TYPE/SIZE, and truncated or corrupt data.
    """
    path = Path(path)
    try:
        blob = path.read_bytes()
    except OSError as err:
        raise BadPointCloud(f'cannot read PCD file {str(path)!r}: {err}') from err
    return parse_pcd(blob, source=str(path))


def read_pcd_xyz(path: str | os.PathLike) -> np.ndarray:
    """Read a PCD file's x, y, z -> (N, 3) float32 in the file's frame, finite points only."""
    cloud = read_pcd(path)
    return structured_to_xyz(cloud.points, source=f'PCD file {str(path)!r}')


def parse_pcd(blob: bytes, *, source: str = '<bytes>') -> PointCloud:
    """Parse the bytes of a whole PCD file (see :func:`read_pcd`)."""
    header = parse_header(blob, source=source)
    body = memoryview(blob)[header.data_offset :]
    if header.encoding == 'ascii':
        points = _decode_ascii(body, header, source)
    elif header.encoding == 'binary':
        points = _decode_binary(body, header, source)
    else:
        points = _decode_binary_compressed(body, header, source)
    return PointCloud(
        points, header.width, header.height, header.viewpoint, header.encoding, header.version
    )


def parse_header(blob: bytes, *, source: str = '<bytes>') -> PcdHeader:
    """Parse the ASCII header up to and including the DATA line."""
    entries: dict[str, list[str]] = {}
    position = 0
    data_offset = None
    while position < min(len(blob), MAX_HEADER_BYTES):
        end = blob.find(b'\n', position)
        if end < 0:
            end = len(blob)
        raw_line = blob[position:end]
        position = end + 1
        try:
            line = raw_line.decode('ascii').strip()
        except UnicodeDecodeError:
            raise BadPointCloud(
                f'{source} is not a PCD file: non-ASCII bytes in its header line {raw_line[:40]!r}'
            ) from None
        if not line or line.startswith('#'):
            continue
        key, *values = line.split()
        key = key.upper()
        if key in entries:
            raise BadPointCloud(f'{source}: PCD header repeats the {key!r} line')
        entries[key] = values
        if key == 'DATA':
            data_offset = min(position, len(blob))
            break
    if data_offset is None:
        raise BadPointCloud(
            f'{source} is not a PCD file (or is truncated): no DATA line in header'
        )
    return _header_from_entries(entries, data_offset, source)


def _header_from_entries(
    entries: dict[str, list[str]], data_offset: int, source: str
) -> PcdHeader:
    def need(key: str) -> list[str]:
        if key not in entries or not entries[key]:
            raise BadPointCloud(f'{source}: PCD header has no {key} line (or it is empty)')
        return entries[key]

    def integer(key: str, text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise BadPointCloud(f'{source}: PCD header {key} {text!r} is not an integer') from None
        if value < 0:
            raise BadPointCloud(f'{source}: PCD header {key} {value!r} is negative')
        return value

    names = need('FIELDS')
    sizes = need('SIZE')
    types = need('TYPE')
    counts = entries.get('COUNT') or ['1'] * len(names)
    for key, values in (('SIZE', sizes), ('TYPE', types), ('COUNT', counts)):
        if len(values) != len(names):
            raise BadPointCloud(
                f'{source}: PCD header has {len(names)} FIELDS {names!r} but {len(values)} '
                f'{key} values {values!r}'
            )
    fields = []
    for name, size_text, type_text, count_text in zip(names, sizes, types, counts):
        size = integer('SIZE', size_text)
        count = integer('COUNT', count_text)
        type_letter = type_text.upper()
        if (type_letter, size) not in PCD_TYPES:
            raise BadPointCloud(
                f'{source}: field {name!r} has unsupported TYPE/SIZE {type_text!r}/{size!r} '
                f'(supported: I and U with 1, 2, 4, 8; F with 4, 8)'
            )
        if count < 1:
            raise BadPointCloud(f'{source}: field {name!r} has COUNT {count!r}; expected >= 1')
        fields.append(PcdField(name, type_letter, size, count))
    seen = [field.name for field in fields if field.name != PADDING_FIELD]
    duplicates = sorted({name for name in seen if seen.count(name) > 1})
    if duplicates:
        raise BadPointCloud(f'{source}: PCD header repeats field name(s) {duplicates!r}')

    width = integer('WIDTH', need('WIDTH')[0])
    height = integer('HEIGHT', entries['HEIGHT'][0]) if entries.get('HEIGHT') else 1
    points = integer('POINTS', entries['POINTS'][0]) if entries.get('POINTS') else width * height
    if points != width * height:
        raise BadPointCloud(
            f'{source}: PCD header POINTS {points!r} != WIDTH {width!r} x HEIGHT {height!r}'
        )
    viewpoint = DEFAULT_VIEWPOINT
    if entries.get('VIEWPOINT'):
        try:
            viewpoint = tuple(float(value) for value in entries['VIEWPOINT'])
        except ValueError:
            raise BadPointCloud(
                f'{source}: PCD header VIEWPOINT {entries["VIEWPOINT"]!r} is not numeric'
            ) from None
        if len(viewpoint) != 7:
            raise BadPointCloud(
                f'{source}: PCD header VIEWPOINT has {len(viewpoint)} values; expected 7'
            )
    encoding = need('DATA')[0].lower()
    if encoding not in ENCODINGS:
        raise BadPointCloud(
            f'{source}: PCD DATA encoding {encoding!r} is not one of {list(ENCODINGS)!r}'
        )
    version = entries.get('VERSION', ['0.7'])[0]
    return PcdHeader(
        version, tuple(fields), width, height, viewpoint, points, encoding, data_offset
    )


def _field_dtype(field: PcdField) -> np.dtype | tuple:
    return field.dtype if field.count == 1 else (field.dtype, (field.count,))


def _output_dtype(header: PcdHeader) -> np.dtype:
    """The native-endian packed dtype of the returned points (padding fields left out)."""
    return np.dtype(
        [
            (field.name, field.dtype.newbyteorder('='), (field.count,))
            if field.count > 1
            else (field.name, field.dtype.newbyteorder('='))
            for field in header.fields
            if field.name != PADDING_FIELD
        ]
    )


def _decode_binary(body: memoryview, header: PcdHeader, source: str) -> np.ndarray:
    record_size = sum(field.nbytes for field in header.fields)
    needed = record_size * header.points
    if len(body) < needed:
        raise BadPointCloud(
            f'{source}: PCD binary data is truncated: {len(body)} bytes for {header.points} '
            f'points of {record_size} bytes (need {needed})'
        )
    names, formats, offsets = [], [], []
    offset = 0
    for field in header.fields:
        if field.name != PADDING_FIELD:
            names.append(field.name)
            formats.append(_field_dtype(field))
            offsets.append(offset)
        offset += field.nbytes
    file_dtype = np.dtype(
        {'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': max(record_size, 1)}
    )
    records = np.frombuffer(body, dtype=file_dtype, count=header.points)
    return _pack(records, _output_dtype(header))


def _decode_binary_compressed(body: memoryview, header: PcdHeader, source: str) -> np.ndarray:
    if len(body) < 8:
        raise BadPointCloud(
            f'{source}: PCD binary_compressed data is truncated: {len(body)} bytes, no size words'
        )
    compressed_size, uncompressed_size = np.frombuffer(body[:8], dtype='<u4').tolist()
    stored_fields = [field for field in header.fields if field.name != PADDING_FIELD]
    without_padding = header.points * sum(field.nbytes for field in stored_fields)
    with_padding = header.points * sum(field.nbytes for field in header.fields)
    if uncompressed_size == without_padding:
        columns = stored_fields
    elif uncompressed_size == with_padding:
        columns = list(header.fields)
    else:
        raise BadPointCloud(
            f'{source}: PCD binary_compressed uncompressed size {uncompressed_size!r} does not '
            f'match {header.points} points of fields {[f.name for f in header.fields]!r} '
            f'(expected {without_padding})'
        )
    if len(body) - 8 < compressed_size:
        raise BadPointCloud(
            f'{source}: PCD binary_compressed data is truncated: header says {compressed_size} '
            f'compressed bytes, file has {len(body) - 8}'
        )
    if uncompressed_size == 0:
        raw = b''
    else:
        if compressed_size == 0:
            raise BadPointCloud(f'{source}: PCD binary_compressed data has compressed size 0')
        raw = lzf.decompress(bytes(body[8 : 8 + compressed_size]), uncompressed_size)
        if raw is None or len(raw) != uncompressed_size:
            got = 'more than expected' if raw is None else f'{len(raw)} bytes'
            raise BadPointCloud(
                f'{source}: PCD binary_compressed data is corrupt: LZF decompression gave {got}, '
                f'header says {uncompressed_size} bytes'
            )
    points = np.empty(header.points, dtype=_output_dtype(header))
    offset = 0
    for field in columns:
        block = field.nbytes * header.points
        if field.name != PADDING_FIELD:
            values = np.frombuffer(
                raw, dtype=field.dtype, count=header.points * field.count, offset=offset
            )
            points[field.name] = values.reshape(points[field.name].shape)
        offset += block
    return points


def _decode_ascii(body: memoryview, header: PcdHeader, source: str) -> np.ndarray:
    try:
        tokens = bytes(body).decode('ascii').split()
    except UnicodeDecodeError:
        raise BadPointCloud(f'{source}: PCD ascii data holds non-ASCII bytes') from None
    values_per_point = sum(field.count for field in header.fields)
    expected = values_per_point * header.points
    if len(tokens) != expected:
        state = 'truncated' if len(tokens) < expected else 'too long'
        raise BadPointCloud(
            f'{source}: PCD ascii data is {state}: {len(tokens)} values for {header.points} '
            f'points of {values_per_point} values (need {expected})'
        )
    table = np.array(tokens, dtype=str).reshape(header.points, values_per_point)
    points = np.empty(header.points, dtype=_output_dtype(header))
    column = 0
    for field in header.fields:
        if field.name != PADDING_FIELD:
            text = table[:, column : column + field.count]
            try:
                if field.type == 'F':
                    values = text.astype(field.dtype)
                else:
                    # Integers go through int64/uint64 first so that range errors are caught.
                    wide = text.astype(np.uint64 if field.type == 'U' else np.int64)
                    info = np.iinfo(field.dtype)
                    if wide.size and (wide.min() < info.min or wide.max() > info.max):
                        raise ValueError(f'value out of range for {field.dtype}')
                    values = wide.astype(field.dtype)
            except (ValueError, OverflowError) as err:
                raise BadPointCloud(
                    f'{source}: PCD ascii field {field.name!r} holds a bad value: {err}'
                ) from None
            points[field.name] = values.reshape(points[field.name].shape)
        column += field.count
    return points


def _pack(records: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """Copy records with offsets/padding into a packed native-endian array."""
    packed = np.empty(records.shape, dtype=dtype)
    for name in dtype.names or ():
        packed[name] = records[name]
    return packed


# --------------------------------------------------------------------------------------------
# Writing


def write_pcd(
    path: str | os.PathLike,
    points: np.ndarray | PointCloud,
    *,
    fields: list[str] | tuple[str, ...] | None = None,
    encoding: str = 'binary_compressed',
    width: int | None = None,
    height: int | None = None,
    viewpoint: tuple[float, ...] | None = None,
) -> None:
    """Write a PCD v0.7 file atomically.

    ``points`` is one of:
    - a plain (N, K) numeric array, with ``fields`` naming its K columns (default ``x y z`` for
      K = 3 and ``x y z intensity`` for K = 4); all columns share the array's dtype;
    - a structured array (N,) or organised (H, W); ``fields`` optionally picks and orders the
      fields to write; ``count > 1`` sub-array fields are written with that COUNT;
    - a :class:`PointCloud` (its width, height and viewpoint are kept unless given).

    ``width``/``height`` default to N x 1 (or W x H of an organised array). Values are written
    little-endian; ascii floats with 9 (float32) or 17 (float64) significant digits, so every
    encoding reads back bit for bit.
    """
    if encoding not in ENCODINGS:
        raise BadPointCloud(f'PCD encoding {encoding!r} is not one of {list(ENCODINGS)!r}')
    if isinstance(points, PointCloud):
        width = points.width if width is None else width
        height = points.height if height is None else height
        viewpoint = points.viewpoint if viewpoint is None else viewpoint
        points = points.points
    records = _as_records(np.asarray(points), fields)
    if records.ndim == 2 and width is None and height is None:
        height, width = records.shape
    records = records.reshape(-1)
    count = records.shape[0]
    width = count if width is None else int(width)
    height = (count // width if width else 1) if height is None else int(height)
    if width * height != count:
        raise BadPointCloud(f'PCD WIDTH {width!r} x HEIGHT {height!r} != {count} points')
    viewpoint = DEFAULT_VIEWPOINT if viewpoint is None else tuple(float(v) for v in viewpoint)
    if len(viewpoint) != 7:
        raise BadPointCloud(
            f'PCD VIEWPOINT needs 7 values (tx ty tz qw qx qy qz), got {viewpoint!r}'
        )

    header_fields = [
        _pcd_field(name, records.dtype.fields[name][0]) for name in records.dtype.names
    ]
    header = _format_header(header_fields, width, height, viewpoint, count, encoding)
    if encoding == 'ascii':
        body = _encode_ascii(records, header_fields)
    elif encoding == 'binary':
        body = records.tobytes()
    else:
        body = _encode_binary_compressed(records)
    atomic_write_bytes(path, header.encode('ascii') + body)


def _as_records(points: np.ndarray, fields: list[str] | tuple[str, ...] | None) -> np.ndarray:
    """Turn the accepted inputs into a little-endian, packed structured array."""
    if points.dtype.names is not None:
        names = list(points.dtype.names) if fields is None else list(fields)
        unknown = [name for name in names if name not in points.dtype.names]
        if unknown:
            raise BadPointCloud(
                f'fields {unknown!r} not in the structured array {list(points.dtype.names)!r}'
            )
        dtype = []
        for name in names:
            base, shape = points.dtype.fields[name][0].base, points.dtype.fields[name][0].shape
            dtype.append(
                (name, base.newbyteorder('<'), shape) if shape else (name, base.newbyteorder('<'))
            )
        records = np.empty(points.shape, dtype=dtype)
        for name in names:
            records[name] = points[name]
        return records
    if points.ndim != 2:
        raise BadPointCloud(
            f'points must be a (N, K) array or a structured array, got shape {points.shape!r}'
        )
    columns = points.shape[1]
    if fields is None:
        defaults = {3: ['x', 'y', 'z'], 4: ['x', 'y', 'z', 'intensity']}
        if columns not in defaults:
            raise BadPointCloud(
                f'a (N, {columns}) array needs fields= naming its {columns} columns'
            )
        fields = defaults[columns]
    if len(fields) != columns:
        raise BadPointCloud(f'{len(fields)} field names {list(fields)!r} for {columns} columns')
    if len(set(fields)) != len(fields) or PADDING_FIELD in fields:
        raise BadPointCloud(f'field names must be unique and not {PADDING_FIELD!r}: {fields!r}')
    base = points.dtype.newbyteorder('<')
    records = np.empty(points.shape[0], dtype=[(name, base) for name in fields])
    for column, name in enumerate(fields):
        records[name] = points[:, column]
    return records


def _pcd_field(name: str, dtype: np.dtype) -> PcdField:
    base = dtype.base
    type_letter = NUMPY_KIND_TO_PCD.get(base.kind)
    if type_letter is None or (type_letter, base.itemsize) not in PCD_TYPES:
        raise BadPointCloud(f'field {name!r} has dtype {base!r}, which PCD cannot store')
    if ' ' in name or not name:
        raise BadPointCloud(f'PCD field names cannot be empty or hold spaces: {name!r}')
    return PcdField(name, type_letter, base.itemsize, math.prod(dtype.shape) or 1)


def _format_header(
    fields: list[PcdField],
    width: int,
    height: int,
    viewpoint: tuple[float, ...],
    count: int,
    encoding: str,
) -> str:
    lines = [
        '# .PCD v0.7 - Point Cloud Data file format',
        'VERSION 0.7',
        'FIELDS ' + ' '.join(field.name for field in fields),
        'SIZE ' + ' '.join(str(field.size) for field in fields),
        'TYPE ' + ' '.join(field.type for field in fields),
        'COUNT ' + ' '.join(str(field.count) for field in fields),
        f'WIDTH {width}',
        f'HEIGHT {height}',
        'VIEWPOINT ' + ' '.join(f'{value:.17g}' for value in viewpoint),
        f'POINTS {count}',
        f'DATA {encoding}',
    ]
    return '\n'.join(lines) + '\n'


def _encode_ascii(records: np.ndarray, fields: list[PcdField]) -> bytes:
    if not records.shape[0]:
        return b''
    columns, formats = [], []
    for field in fields:
        values = records[field.name].reshape(records.shape[0], field.count)
        columns.append(values.astype(np.float64 if field.type == 'F' else object))
        number_format = {('F', 4): '%.9g', ('F', 8): '%.17g'}.get((field.type, field.size), '%d')
        formats.extend([number_format] * field.count)
    table = np.concatenate(columns, axis=1) if len(columns) > 1 else columns[0]
    row_format = ' '.join(formats)
    lines = [row_format % tuple(row) for row in table.tolist()]
    return ('\n'.join(lines) + '\n').encode('ascii')


def _encode_binary_compressed(records: np.ndarray) -> bytes:
    columns = [np.ascontiguousarray(records[name]).tobytes() for name in records.dtype.names]
    raw = b''.join(columns)
    if not raw:
        return np.array([0, 0], dtype='<u4').tobytes()
    # LZF output can exceed its input by a little on incompressible data; leave room.
    compressed = lzf.compress(raw, len(raw) + len(raw) // 16 + 64)
    if compressed is None:  # pragma: no cover - the bound above is LZF's worst case
        raise BadPointCloud('LZF compression of the PCD data failed')
    return np.array([len(compressed), len(raw)], dtype='<u4').tobytes() + compressed
