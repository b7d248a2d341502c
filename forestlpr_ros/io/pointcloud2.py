"""sensor_msgs/PointCloud2 <-> numpy without ROS (sensor_msgs_py is not on the registry).

Works on any object shaped like a PointCloud2 message: ``height``, ``width``, ``fields`` (each
with ``name``, ``offset``, ``datatype``, ``count``), ``is_bigendian``, ``point_step``,
``row_step``, ``data`` (bytes, bytearray, array.array('B'), a uint8 numpy array or a list of
ints) and ``is_dense``. That covers rclpy messages and rosbags' message dataclasses alike.

Decoding is one vectorised numpy view: a structured dtype with the message's field offsets and
``itemsize = point_step``, laid over the buffer with strides (row_step, point_step), so point
padding, row padding (height > 1) and big-endian data cost nothing per point in Python.

PointField datatypes: 1 INT8, 2 UINT8, 3 INT16, 4 UINT16, 5 INT32, 6 UINT32, 7 FLOAT32,
8 FLOAT64. ``count > 1`` fields become sub-arrays of shape (count,); ``count == 0`` (written by
some drivers) is read as 1.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from forestlpr_ros.errors import BadPointCloud

INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
DATATYPE_TO_NUMPY = {
    INT8: 'i1',
    UINT8: 'u1',
    INT16: 'i2',
    UINT16: 'u2',
    INT32: 'i4',
    UINT32: 'u4',
    FLOAT32: 'f4',
    FLOAT64: 'f8',
}
NUMPY_TO_DATATYPE = {
    np.dtype(code).str[1:]: datatype for datatype, code in DATATYPE_TO_NUMPY.items()
}


@dataclass(frozen=True)
class FieldLayout:
    """One PointField: name, byte offset in the point, datatype code (1-8), count."""

    name: str
    offset: int
    datatype: int
    count: int = 1


@dataclass(frozen=True)
class CloudLayout:
    """Everything a PointCloud2 needs besides the header (stamp, frame_id).

    ``data`` is ``height * row_step`` bytes; ``is_bigendian`` is always False here (data is
    written little-endian).
    """

    fields: tuple[FieldLayout, ...]
    height: int
    width: int
    point_step: int
    row_step: int
    data: bytes
    is_bigendian: bool = False
    is_dense: bool = True


# --------------------------------------------------------------------------------------------
# Decoding


def cloud_dtype(msg: object) -> np.dtype:
    """The structured dtype of one point of ``msg``: field offsets, itemsize = point_step."""
    fields = list(getattr(msg, 'fields', None) or ())
    if not fields:
        raise BadPointCloud('PointCloud2 has no fields')
    point_step = int(msg.point_step)
    byte_order = '>' if msg.is_bigendian else '<'
    names, formats, offsets = [], [], []
    for field in fields:
        name = str(field.name)
        datatype = int(field.datatype)
        count = max(int(field.count), 1)
        offset = int(field.offset)
        if datatype not in DATATYPE_TO_NUMPY:
            raise BadPointCloud(
                f'PointCloud2 field {name!r} has datatype {datatype!r}; expected 1-8 '
                f'(INT8 ... FLOAT64)'
            )
        if name in names:
            raise BadPointCloud(f'PointCloud2 has two fields named {name!r}')
        base = np.dtype(byte_order + DATATYPE_TO_NUMPY[datatype])
        if offset < 0 or offset + base.itemsize * count > point_step:
            raise BadPointCloud(
                f'PointCloud2 field {name!r} (offset {offset!r}, {base.itemsize * count} bytes) '
                f'does not fit in point_step {point_step!r}'
            )
        names.append(name)
        formats.append(base if count == 1 else (base, (count,)))
        offsets.append(offset)
    return np.dtype(
        {'names': names, 'formats': formats, 'offsets': offsets, 'itemsize': point_step}
    )


def _buffer(data: object) -> np.ndarray:
    if isinstance(data, np.ndarray):
        return np.ascontiguousarray(data, dtype=np.uint8).reshape(-1)
    if isinstance(data, (list, tuple)):
        return np.asarray(data, dtype=np.uint8)
    try:
        return np.frombuffer(memoryview(data).cast('B'), dtype=np.uint8)
    except TypeError as err:
        raise BadPointCloud(
            f'PointCloud2 data of type {type(data).__name__!r} is no buffer'
        ) from err


def cloud_view(msg: object, dtype: np.dtype | None = None) -> np.ndarray:
    """A zero-copy (height, width) view of the message's points with ``dtype`` (default all).

    Raises BadPointCloud when point_step, row_step, width, height and the data length do not
    agree.
    """
    if dtype is None:
        dtype = cloud_dtype(msg)
    height, width = int(msg.height), int(msg.width)
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    if height < 0 or width < 0:
        raise BadPointCloud(f'PointCloud2 has negative size {height!r} x {width!r}')
    buffer = _buffer(msg.data)
    if height == 0 or width == 0:
        return np.empty((height, width), dtype=dtype)
    if point_step <= 0:
        raise BadPointCloud(f'PointCloud2 point_step {point_step!r} must be > 0')
    if row_step < width * point_step:
        raise BadPointCloud(
            f'PointCloud2 row_step {row_step!r} < width {width!r} x point_step {point_step!r}'
        )
    needed = (height - 1) * row_step + width * point_step
    if buffer.size < needed:
        raise BadPointCloud(
            f'PointCloud2 data is truncated: {buffer.size} bytes, {height} x {width} points '
            f'with point_step {point_step} and row_step {row_step} need {height * row_step}'
        )
    if buffer.size > height * row_step:
        raise BadPointCloud(
            f'PointCloud2 data has {buffer.size} bytes, more than height {height} x row_step '
            f'{row_step} = {height * row_step}'
        )
    return np.ndarray(
        shape=(height, width), dtype=dtype, buffer=buffer, strides=(row_step, point_step)
    )


def cloud_to_array(msg: object, *, organised: bool = False) -> np.ndarray:
    """Decode every field -> packed, native-endian structured array.

    Shape (height * width,) in row-major order, or (height, width) with ``organised=True``.
    Nothing is dropped here (NaN points stay); ``count > 1`` fields are (count,) sub-arrays.
    """
    view = cloud_view(msg)
    packed_dtype = np.dtype(
        [
            (
                name,
                view.dtype.fields[name][0].base.newbyteorder('='),
                view.dtype.fields[name][0].shape,
            )
            for name in view.dtype.names
        ]
    )
    out = np.empty(view.shape, dtype=packed_dtype)
    for name in view.dtype.names:
        out[name] = view[name]
    return out if organised else out.reshape(-1)


def cloud_to_xyz(msg: object, *, keep_nan: bool = False) -> np.ndarray:
    """Decode x, y, z -> (N, 3) float32 (message frame, metres); points with NaN/inf dropped."""
    full = cloud_dtype(msg)
    missing = [axis for axis in ('x', 'y', 'z') if axis not in full.names]
    if missing:
        raise BadPointCloud(
            f'PointCloud2 has no field(s) {missing!r}; fields are {list(full.names)!r}'
        )
    xyz_dtype = np.dtype(
        {
            'names': ['x', 'y', 'z'],
            'formats': [full.fields[axis][0] for axis in ('x', 'y', 'z')],
            'offsets': [full.fields[axis][1] for axis in ('x', 'y', 'z')],
            'itemsize': full.itemsize,
        }
    )
    for axis in ('x', 'y', 'z'):
        if xyz_dtype.fields[axis][0].shape:
            raise BadPointCloud(f'PointCloud2 field {axis!r} has count > 1; expected 1')
    view = cloud_view(msg, xyz_dtype).reshape(-1)
    xyz = np.empty((view.shape[0], 3), dtype=np.float32)
    xyz[:, 0] = view['x']
    xyz[:, 1] = view['y']
    xyz[:, 2] = view['z']
    # the flat check is ~20x cheaper than the per-point one; most clouds have no NaN
    if not keep_nan and not np.isfinite(xyz).all():
        xyz = xyz[np.isfinite(xyz).all(axis=1)]
    return xyz


# --------------------------------------------------------------------------------------------
# Encoding


def array_to_cloud_fields(points: np.ndarray) -> CloudLayout:
    """A structured array (N,) or organised (H, W) -> CloudLayout, offsets and padding kept.

    The array's own field offsets and itemsize become the PointField offsets and point_step;
    values are written little-endian.
    """
    points = np.asarray(points)
    if points.dtype.names is None:
        raise BadPointCloud(f'expected a structured array, got dtype {points.dtype!r}')
    if points.ndim not in (1, 2):
        raise BadPointCloud(f'structured points must be (N,) or (H, W), got {points.shape!r}')
    height, width = (1, points.shape[0]) if points.ndim == 1 else points.shape
    fields, little = [], []
    for name in points.dtype.names:
        field_dtype, offset = points.dtype.fields[name][:2]
        base = field_dtype.base
        datatype = NUMPY_TO_DATATYPE.get(base.str[1:])
        if datatype is None:
            raise BadPointCloud(
                f'field {name!r} has dtype {base!r}, which PointCloud2 cannot hold'
            )
        if len(field_dtype.shape) > 1:
            raise BadPointCloud(
                f'field {name!r} has shape {field_dtype.shape!r}; expected (count,)'
            )
        count = field_dtype.shape[0] if field_dtype.shape else 1
        fields.append(FieldLayout(name, int(offset), datatype, int(count)))
        little.append(base.newbyteorder('<') if count == 1 else (base.newbyteorder('<'), (count,)))
    out_dtype = np.dtype(
        {
            'names': list(points.dtype.names),
            'formats': little,
            'offsets': [field.offset for field in fields],
            'itemsize': points.dtype.itemsize,
        }
    )
    point_step = out_dtype.itemsize
    out = np.zeros((height, width), dtype=out_dtype)  # zeros: padding bytes are defined
    for name in points.dtype.names:
        out[name] = points[name].reshape(out[name].shape)
    is_dense = True
    if all(axis in points.dtype.names for axis in ('x', 'y', 'z')):
        is_dense = bool(all(np.isfinite(points[axis]).all() for axis in ('x', 'y', 'z')))
    return CloudLayout(
        fields=tuple(fields),
        height=int(height),
        width=int(width),
        point_step=point_step,
        row_step=point_step * int(width),
        data=out.tobytes(),
        is_dense=is_dense,
    )


def xyz_to_cloud_fields(
    points: np.ndarray,
    *,
    field_names: tuple[str, ...] | list[str] | None = None,
    dtype: str | np.dtype = np.float32,
) -> CloudLayout:
    """Points -> CloudLayout (fields, point_step, row_step, little-endian data bytes).

    ``points`` is (N, 3) (fields x, y, z), (N, 4) (x, y, z, intensity), (N, K) with
    ``field_names``, or a structured array (see :func:`array_to_cloud_fields`). Plain arrays are
    stored packed as ``dtype`` (float32 by default; point_step = 4 K).
    """
    points = np.asarray(points)
    if points.dtype.names is not None:
        return array_to_cloud_fields(points)
    if points.ndim != 2:
        raise BadPointCloud(f'points must be (N, K) or structured, got shape {points.shape!r}')
    columns = points.shape[1]
    if field_names is None:
        defaults = {3: ('x', 'y', 'z'), 4: ('x', 'y', 'z', 'intensity')}
        if columns not in defaults:
            raise BadPointCloud(f'(N, {columns}) points need field_names for their columns')
        field_names = defaults[columns]
    if len(field_names) != columns or len(set(field_names)) != columns:
        raise BadPointCloud(f'field_names {list(field_names)!r} do not name {columns} columns')
    value_dtype = np.dtype(dtype).newbyteorder('<')
    if NUMPY_TO_DATATYPE.get(value_dtype.str[1:]) is None:
        raise BadPointCloud(f'dtype {value_dtype!r} cannot be held in a PointCloud2')
    data = np.ascontiguousarray(points, dtype=value_dtype)
    datatype = NUMPY_TO_DATATYPE[value_dtype.str[1:]]
    step = value_dtype.itemsize
    fields = tuple(FieldLayout(name, i * step, datatype, 1) for i, name in enumerate(field_names))
    xyz_columns = [field_names.index(axis) for axis in ('x', 'y', 'z') if axis in field_names]
    is_dense = bool(np.isfinite(data[:, xyz_columns]).all()) if xyz_columns else True
    return CloudLayout(
        fields=fields,
        height=1,
        width=int(points.shape[0]),
        point_step=step * columns,
        row_step=step * columns * int(points.shape[0]),
        data=data.tobytes(),
        is_dense=is_dense,
    )
