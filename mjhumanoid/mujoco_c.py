"""MuJoCo's C functions as numba external functions, so a compiled loop can step the physics by itself.

Calling MuJoCo through its Python bindings has a per-call overhead, and one stable-PD physics step needed nine calls,
240 steps per simulated second: a large share of the step (measured: docs/code-notes.md#mujoco_c). Declared here, the
same C functions are called straight from ``numba.njit`` code (see :func:`mjhumanoid.stable_pd.StablePD.advance`),
with no Python in between.

The functions are resolved by name in the ``libmujoco`` the ``mujoco`` package ships (the very library its
bindings use, so ``model_address``/``data_address`` pointers are valid for it). Pointers travel as ``uintp``.
Compiled code that uses them can be cached: it refers to the symbols by name (:mod:`mjhumanoid.kernel_cache`
clears numba's cache when this module, or any other kernel module, changes).

Compiled code reads an ``mjData`` through :class:`DataViews`: one numba record (:mod:`mjhumanoid.compiled_record`)
holding the addresses and the array views that the kernels use, built once per ``mjData`` (its buffers never
move). The bindings give no array views of three things a whole control step needs: the simulation time, the
number of contacts and the contacts' geom pairs. :func:`data_views` views them in place, at addresses it finds in
the ``mjData`` struct (the time by a sentinel value, ``ncon`` after the timer statistics, the contacts at the
start of the arena, whose pointer precedes ``qpos``'s) and checks against the bindings
(:func:`_check_contact_views`, once per model), so that one compiled call can run a control step from the
physics to the fall check.

Caveat: the bindings turn MuJoCo's fatal errors (``mju_error``, e.g. an exhausted arena) into a Python
``mujoco.FatalError`` only around their own calls. Called from compiled code, MuJoCo's default handler prints
the error and exits the process. Warnings (divergence, contact overflow) are recorded in ``mjData.warning`` as
always; MuJoCo's default handler may also append them to ``MUJOCO_LOG.TXT`` in the working directory (seen once
in a test run of the divergence checks, hence its line in ``.gitignore``).
"""

from __future__ import annotations

import ctypes
from pathlib import Path

import llvmlite.binding as llvm
import mujoco
import numba
import numpy as np
from numba import types
from numba.experimental import structref

from mjhumanoid.compiled_record import compiled_record

__all__ = [
    "model_address", "data_address", "mj_step1", "mj_step2", "mj_kinematics", "mj_comPos", "mj_crb",
    "mj_factorM", "mj_rne", "mj_solveM", "mju_copy", "DataViews", "data_views",
]


def _load_libmujoco() -> None:
    package = Path(mujoco.__file__).resolve().parent
    libraries = sorted(package.glob("libmujoco.so*")) + sorted(package.glob("libmujoco*.dylib"))
    if not libraries:
        raise ImportError(f"no libmujoco shared library next to the mujoco package in {package}")
    llvm.load_library_permanently(str(libraries[0]))


_load_libmujoco()

_ptr = types.uintp
_model_data = types.void(_ptr, _ptr)
mj_step1 = types.ExternalFunction("mj_step1", _model_data)
mj_step2 = types.ExternalFunction("mj_step2", _model_data)
mj_kinematics = types.ExternalFunction("mj_kinematics", _model_data)
mj_comPos = types.ExternalFunction("mj_comPos", _model_data)
mj_crb = types.ExternalFunction("mj_crb", _model_data)
mj_factorM = types.ExternalFunction("mj_factorM", _model_data)
#: mj_rne(m, d, flg_acc, result): result = M qacc + C if flg_acc else C (bias: gravity, Coriolis, centrifugal).
mj_rne = types.ExternalFunction("mj_rne", types.void(_ptr, _ptr, types.intc, _ptr))
#: mj_solveM(m, d, x, y, n): x = M^-1 y for n right-hand sides, from the factorisation of mj_factorM.
mj_solveM = types.ExternalFunction("mj_solveM", types.void(_ptr, _ptr, _ptr, _ptr, types.intc))
#: mju_copy(res, vec, n): copy n mjtNums.
mju_copy = types.ExternalFunction("mju_copy", types.void(_ptr, _ptr, types.intc))


def model_address(model: mujoco.MjModel) -> int:
    """The ``mjModel*`` behind a bindings ``MjModel``."""
    return int(model._address)


def data_address(data: mujoco.MjData) -> int:
    """The ``mjData*`` behind a bindings ``MjData``."""
    return int(data._address)


class DataViews(structref.StructRefProxy):
    """What compiled code needs of one ``mjData``: the model and data addresses (for MuJoCo's C functions) and
    views of the arrays the kernels read or write. Build it with :func:`data_views`; in Python, ``mj_model`` and
    ``mj_data`` are the bindings' structs it views."""


DATA_VIEW_FIELDS = ("model", "data", "qpos", "qvel", "ctrl", "xpos", "xmat", "xipos", "xquat", "cvel", "subtree_com",
                    "warning_number", "time", "ncon", "contact_geom")
compiled_record(DataViews, DATA_VIEW_FIELDS)


@numba.njit(cache=True)
def _new_data_views(*fields):  # pragma: no cover - compiled
    return DataViews(*fields)


_HEADER_SCAN = 512  # bytes after ncon searched for the time and the qpos pointer (both within the struct)
_CONTACT_SIZE = 608  # bytes of an mjContact in MuJoCo 4.0 (checked against the bindings' strides)
_CONTACT_GEOM = 564  # offset of mjContact.geom in it
_checked_models: set[int] = set()


def _view(address: int, dtype: type, count: int) -> np.ndarray:
    return np.frombuffer((ctypes.c_char * (count * np.dtype(dtype).itemsize)).from_address(address), dtype=dtype)


def _header_views(data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """In-place views of ``data``'s time (1,), ncon (1,) and contacts' geom pairs (room for the arena's, 2)."""
    timer = data.timer.duration  # mjTimerStat's first field, one row per timer
    ncon_address = timer.ctypes.data + timer.strides[0] * timer.shape[0]  # ncon follows timer[mjNTIMER]
    header = _view(ncon_address, np.uint64, _HEADER_SCAN // 8)
    saved, sentinel = data.time, 1234567.890625
    data.time = sentinel
    times = np.flatnonzero(header.view(np.float64) == sentinel)
    data.time = saved
    qpos_field = np.flatnonzero(header == data.qpos.ctypes.data)  # also void* buffer's value: qpos starts it
    if len(times) != 1 or not 1 <= len(qpos_field) <= 2:
        raise RuntimeError(f"mjData's layout in MuJoCo {mujoco.__version__} is not the one mjhumanoid/mujoco_c.py "
                           "reads (time and qpos pointer not found after ncon)")
    arena = int(header[qpos_field[-1] - 1])  # void* arena precedes mjtNum* qpos; contacts start the arena
    rows = (data.model.narena - _CONTACT_GEOM - 8) // _CONTACT_SIZE
    geoms = np.lib.stride_tricks.as_strided(_view(arena + _CONTACT_GEOM, np.int32, 2), shape=(rows, 2),
                                            strides=(_CONTACT_SIZE, 4), writeable=False)
    return (_view(ncon_address + 8 * int(times[0]), np.float64, 1), _view(ncon_address, np.int32, 1), geoms)


def _check_contact_views(model: mujoco.MjModel) -> None:
    """Check the in-place views against the bindings on a scratch mjData of ``model`` put into the floor."""
    data = mujoco.MjData(model)
    data.qpos[:] = 0.0  # every body at the origin: through the floor, or overlapping
    mujoco.mj_forward(model, data)
    time, ncon, geoms = _header_views(data)
    data.time = 0.5
    contacts = data.contact
    ok = (ncon[0] == data.ncon and time[0] == 0.5 and np.array_equal(geoms[:data.ncon], contacts.geom)
          and (data.ncon == 0 or (contacts.geom.strides[0] == _CONTACT_SIZE
                                  and contacts.geom.ctypes.data - contacts.dist.ctypes.data == _CONTACT_GEOM)))
    if not ok:
        raise RuntimeError(f"mjData's contacts in MuJoCo {mujoco.__version__} are not laid out as "
                           "mjhumanoid/mujoco_c.py reads them (ncon, time or contact geoms differ from the bindings)")


def data_views(model: mujoco.MjModel, data: mujoco.MjData) -> DataViews:
    """The :class:`DataViews` of ``data`` (of ``model``); valid as long as both live (they are kept alive)."""
    if data.qpos.shape[0] != model.nq or data.qvel.shape[0] != model.nv:
        raise ValueError(f"data (nq {data.qpos.shape[0]}, nv {data.qvel.shape[0]}) is not of this model "
                         f"(nq {model.nq}, nv {model.nv})")
    if model_address(model) not in _checked_models:
        _check_contact_views(model)
        _checked_models.add(model_address(model))
    views = _new_data_views(model_address(model), data_address(data), *(getattr(data, name) for name in
                            DATA_VIEW_FIELDS[2:-4]), data.warning.number, *_header_views(data))
    views.mj_model, views.mj_data = model, data  # for Python callers; also keeps the addressed structs alive
    return views
