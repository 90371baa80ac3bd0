"""Frame YAML as the OPV2V family publishes it: the numpy and tuple tags, read without running any code.

OPV2V, V2XSet, V2V4Real and OPV2V-H frame files were written by ``yaml.dump`` of dicts holding numpy
values, so next to plain YAML they carry PyYAML's pickle-style Python tags (the readers of those datasets
use PyYAML's unsafe ``Loader``, which would run any callable a file names). `FrameLoader` is the safe
loader plus constructors for exactly these tags, each building a plain value from the node's data:

- ``!!python/object/apply:numpy.core.multiarray.scalar [dtype, !!binary data]`` (``numpy._core`` in
  files dumped under numpy 2): a numpy scalar -> a Python float, int or bool (V2XSet ``plan_trajectory``,
  V2V4Real ``gps``);
- ``!!python/object/apply:numpy.core.multiarray._reconstruct`` with ``args [!!python/name:numpy.ndarray
  '', (0,), b'b']`` and ``state (1, shape, dtype, is_fortran, !!binary data)``: an ndarray -> nested lists
  of Python numbers (V2V4Real ``lidar_pose`` as a 4 x 4 matrix, OPV2V ``additional.yaml`` intrinsics);
- ``!!python/object/apply:numpy.dtype`` with ``args [code, align, copy]`` and ``state (3, byteorder, ...)``:
  only as the dtype of the two above, numeric codes only (b1, i1..i8, u1..u8, f2..f8);
- ``!!python/tuple`` -> a list, and PyYAML's plain builtins (``python/none``, ``bool``, ``int``, ``long``,
  ``float``, ``str``, ``unicode``) -> those values.

Every value comes out as YAML's own plain types (numbers, strings, lists, dicts), so a parsed file equals
its msgpack copy. Any other tag (``!!python/object/apply:os.system``, ``!!python/name:...`` outside an
ndarray, a local ``!tag``) is refused with `TagRefused`, which carries the line and the tag.

Floats: like OpenCOOD's loader, a number with an exponent and no dot (``1e-5``, ``2E3``) is a float, not the
string YAML 1.1 makes of it.
"""

from __future__ import annotations

import re

import numpy as np
import yaml
from yaml.constructor import ConstructorError
from yaml.nodes import MappingNode, Node, ScalarNode, SequenceNode

PY = "tag:yaml.org,2002:python/"
NUMPY_MODULES = ("numpy.core.multiarray", "numpy._core.multiarray")  # numpy 1.x dumps, numpy 2.x dumps
_DTYPE_CODE = re.compile(r"b1|[iu][1248]|f[248]")
_BYTE_ORDERS = {"<": "<", ">": ">", "|": "|", "=": "="}
_EXPONENT_FLOAT = re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$")
ALLOWED_TAGS_TEXT = "numpy scalars, numpy arrays, numpy dtypes, Python tuples and plain builtins"


class TagRefused(ConstructorError):
    """A tag this loader does not build: `tag` and `line` (1-based) name it; nothing was constructed."""

    def __init__(self, tag: str, node: Node, why: str) -> None:
        self.tag = tag
        self.line = node.start_mark.line + 1
        super().__init__(None, None, f"tag {_short(tag)} {why}", node.start_mark)


def _short(tag: str) -> str:
    return "!!" + tag[len("tag:yaml.org,2002:"):] if tag.startswith("tag:yaml.org,2002:") else tag


class _Part:
    """A dtype or ``!!python/name:numpy.ndarray``: only read inside a numpy scalar or array, never a value."""

    def __init__(self, node: Node, dtype: np.dtype | None = None) -> None:
        self.tag, self.node, self.dtype = node.tag, node, dtype


class FrameLoader(yaml.CSafeLoader if yaml.__with_libyaml__ else yaml.SafeLoader):  # type: ignore[misc]
    """yaml's safe loader (libyaml's parser where installed) plus the numpy and tuple tags, nothing else."""


def _bad(node: Node, what: str) -> TagRefused:
    return TagRefused(node.tag, node, f"holds {what}")


def _args_and_state(loader: FrameLoader, node: Node) -> tuple[list, object]:
    """An ``apply`` node's (args, state): the sequence form ``[a, b]`` or the mapping form ``{args, state}``."""
    if isinstance(node, SequenceNode):
        return loader.construct_sequence(node, deep=True), None
    if isinstance(node, MappingNode):
        value = loader.construct_mapping(node, deep=True)
        extra = set(value) - {"args", "state"}
        if extra:
            raise _bad(node, f"keys PyYAML's numpy dumps never write: {sorted(extra)}")
        args = value.get("args", [])
        if not isinstance(args, list):
            raise _bad(node, "args that are not a sequence")
        return args, value.get("state")
    raise _bad(node, "a scalar where a sequence or mapping belongs")


def _dtype(loader: FrameLoader, node: Node) -> _Part:
    args, state = _args_and_state(loader, node)
    if not args or not isinstance(args[0], str) or _DTYPE_CODE.fullmatch(args[0]) is None:
        code = args[0] if args else None
        raise _bad(node, f"dtype code {code!r}; only numeric codes (b1, i1..i8, u1..u8, f2..f8) are read")
    dtype = np.dtype(args[0])
    if state is not None:
        if not isinstance(state, list) or len(state) < 5 or state[1] not in _BYTE_ORDERS:
            raise _bad(node, f"a dtype state that is not (3, byteorder, None, None, None, ...): {state!r}")
        if any(v is not None for v in state[2:5]):
            raise _bad(node, "a structured or sub-array dtype")
        if state[1] in "<>":
            dtype = dtype.newbyteorder(state[1])
    return _Part(node, dtype)


def _scalar(loader: FrameLoader, node: Node) -> float | int | bool:
    args, state = _args_and_state(loader, node)
    if state is not None or len(args) != 2:
        raise _bad(node, "other than (dtype, data)")
    part, data = args
    if not isinstance(part, _Part) or part.dtype is None or not isinstance(data, bytes):
        raise _bad(node, "other than a numpy dtype and !!binary data")
    dtype = part.dtype
    if len(data) != dtype.itemsize:
        raise _bad(node, f"{len(data)} bytes of data for a {dtype.itemsize}-byte {dtype.name}")
    return np.frombuffer(data, dtype=dtype, count=1)[0].item()


def _reconstruct(loader: FrameLoader, node: Node) -> list:
    args, state = _args_and_state(loader, node)
    if len(args) != 3 or not isinstance(args[0], _Part) or args[0].dtype is not None:
        raise _bad(node, "arguments other than (numpy.ndarray, (0,), b'b')")
    if not isinstance(state, list) or len(state) != 5 or state[0] != 1:
        raise _bad(node, "a state other than (1, shape, dtype, is_fortran, data)")
    _, shape, part, fortran, data = state
    if not isinstance(shape, list) or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0
                                              for v in shape):
        raise _bad(node, f"shape {shape!r}")
    if not isinstance(part, _Part) or part.dtype is None or not isinstance(fortran, bool) \
            or not isinstance(data, bytes):
        raise _bad(node, "a state other than (1, shape, dtype, is_fortran, !!binary data)")
    dtype = part.dtype
    count = int(np.prod(shape, dtype=np.int64))
    if len(data) != count * dtype.itemsize:
        raise _bad(node, f"{len(data)} bytes of data for shape {shape} of {dtype.name}")
    arr = np.frombuffer(data, dtype=dtype, count=count).reshape(shape, order="F" if fortran else "C")
    return arr.tolist()


def _apply(loader: FrameLoader, suffix: str, node: Node):
    module, _, name = suffix.rpartition(".")
    if module in NUMPY_MODULES and name == "scalar":
        return _scalar(loader, node)
    if module in NUMPY_MODULES and name == "_reconstruct":
        return _reconstruct(loader, node)
    if suffix == "numpy.dtype":
        return _dtype(loader, node)
    raise TagRefused(node.tag, node, f"is not read (only {ALLOWED_TAGS_TEXT}); nothing was run")


def _name(loader: FrameLoader, suffix: str, node: Node):
    if suffix == "numpy.ndarray":
        return _Part(node)
    raise TagRefused(node.tag, node, f"is not read (only {ALLOWED_TAGS_TEXT}); nothing was run")


def _refuse_python(loader: FrameLoader, suffix: str, node: Node):
    raise TagRefused(node.tag, node, f"is not read (only {ALLOWED_TAGS_TEXT}); nothing was run")


def _refuse_unknown(loader: FrameLoader, node: Node):
    raise TagRefused(node.tag, node, "is not a YAML tag this reader knows")


def _builtin(convert):
    def construct(loader: FrameLoader, node: Node):
        if not isinstance(node, ScalarNode):
            raise _bad(node, "a collection where a scalar belongs")
        text = loader.construct_scalar(node)
        try:
            return convert(text)
        except ValueError:
            raise _bad(node, f"{text!r}") from None

    return construct


def _python_bool(text: str) -> bool:
    low = text.lower()
    if low in ("true", "yes", "on", "1"):
        return True
    if low in ("false", "no", "off", "0"):
        return False
    raise ValueError(text)


def _tuple(loader: FrameLoader, node: Node) -> list:
    if not isinstance(node, SequenceNode):
        raise _bad(node, "a non-sequence")
    return loader.construct_sequence(node, deep=True)


FrameLoader.add_implicit_resolver("tag:yaml.org,2002:float", _EXPONENT_FLOAT, list("-+0123456789."))
FrameLoader.add_constructor(PY + "tuple", _tuple)
FrameLoader.add_constructor(PY + "none", _builtin(lambda t: None))
FrameLoader.add_constructor(PY + "bool", _builtin(_python_bool))
FrameLoader.add_constructor(PY + "int", _builtin(int))
FrameLoader.add_constructor(PY + "long", _builtin(int))
FrameLoader.add_constructor(PY + "float", _builtin(float))
FrameLoader.add_constructor(PY + "str", _builtin(str))
FrameLoader.add_constructor(PY + "unicode", _builtin(str))
FrameLoader.add_multi_constructor(PY + "object/apply:", _apply)
FrameLoader.add_multi_constructor(PY + "name:", _name)
FrameLoader.add_multi_constructor(PY, _refuse_python)
FrameLoader.add_constructor(None, _refuse_unknown)


def _refuse_parts(value) -> None:
    """Raise TagRefused for a dtype or ndarray name left as a value of its own (outside a scalar or array)."""
    if isinstance(value, _Part):
        raise TagRefused(value.tag, value.node, "is only read inside a numpy scalar or array")
    if isinstance(value, dict):
        for key, item in value.items():
            _refuse_parts(key)
            _refuse_parts(item)
    elif isinstance(value, list):
        for item in value:
            _refuse_parts(item)


def load_frame_yaml(text: str):
    """Parse YAML text with `FrameLoader`; raises yaml.YAMLError (TagRefused for a tag it does not build)."""
    data = yaml.load(text, Loader=FrameLoader)  # noqa: S506 - FrameLoader is the safe loader plus pure constructors
    if "python/" in text:  # only numpy tags can leave a _Part behind
        _refuse_parts(data)
    return data
