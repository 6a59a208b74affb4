"""MuJoCo's C functions as numba external functions, so a compiled loop can step the physics by itself.

Calling MuJoCo through its Python bindings costs about a microsecond per call, and one stable-PD physics step
needed nine calls; at 240 Hz that overhead was a third of the step. Declared here, the same C functions are called
straight from ``numba.njit`` code (see :func:`mjhumanoid.stable_pd.StablePD.advance`), with no Python in between.

The functions are resolved by name in the ``libmujoco`` the ``mujoco`` package ships (the very library its
bindings use, so ``model_address``/``data_address`` pointers are valid for it). Pointers travel as ``uintp``.
Compiled code that uses them can be cached: it refers to the symbols by name (:mod:`mjhumanoid.kernel_cache`
clears numba's cache when this module, or any other kernel module, changes).

Compiled code reads an ``mjData`` through :class:`DataViews`: one numba record (:mod:`mjhumanoid.compiled_record`)
holding the addresses and the array views that the kernels use, built once per ``mjData`` (its buffers never
move).

Caveat: the bindings turn MuJoCo's fatal errors (``mju_error``, e.g. an exhausted arena) into a Python
``mujoco.FatalError`` only around their own calls. Called from compiled code, MuJoCo's default handler prints
the error and exits the process. Warnings (divergence, contact overflow) are recorded in ``mjData.warning`` as
always; MuJoCo's default handler may also append them to ``MUJOCO_LOG.TXT`` in the working directory (seen once
in a test run of the divergence checks, hence its line in ``.gitignore``).
"""

from __future__ import annotations

from pathlib import Path

import llvmlite.binding as llvm
import mujoco
import numba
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
                    "warning_number")
compiled_record(DataViews, DATA_VIEW_FIELDS)


@numba.njit(cache=True)
def _new_data_views(*fields):  # pragma: no cover - compiled
    return DataViews(*fields)


def data_views(model: mujoco.MjModel, data: mujoco.MjData) -> DataViews:
    """The :class:`DataViews` of ``data`` (of ``model``); valid as long as both live (they are kept alive)."""
    if data.qpos.shape[0] != model.nq or data.qvel.shape[0] != model.nv:
        raise ValueError(f"data (nq {data.qpos.shape[0]}, nv {data.qvel.shape[0]}) is not of this model "
                         f"(nq {model.nq}, nv {model.nv})")
    views = _new_data_views(model_address(model), data_address(data), *(getattr(data, name) for name in
                            DATA_VIEW_FIELDS[2:-1]), data.warning.number)
    views.mj_model, views.mj_data = model, data  # for Python callers; also keeps the addressed structs alive
    return views
