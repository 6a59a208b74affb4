"""Numba records: named bundles of arrays and scalars that compiled kernels take as one argument.

Each argument of a compiled call is unboxed from Python on every call, so a call taking one record is cheaper than one
taking many arrays, or several records (measured: docs/code-notes.md#compiled_record). A record (numba's
``StructRef``) holding the arrays a call site needs, records nested in it included, is therefore passed as its only
bulky argument. Compiled code reads its fields by name. The arrays are shared, not copied: writing into one in place
is seen by the kernels, rebinding the Python name is not.

Define one with a ``StructRefProxy`` subclass and :func:`compiled_record`, and build instances from compiled
code (a ``numba.njit(cache=True)`` function returning ``Proxy(*fields)``), so that nothing is recompiled per
process. Records cannot be pickled: classes holding them leave them out (:class:`PicklesWithoutRecords`) and
rebuild them on first use.
"""

from __future__ import annotations

from numba.core import types
from numba.experimental import structref

__all__ = ["compiled_record", "PicklesWithoutRecords"]


def compiled_record(proxy: type[structref.StructRefProxy], fields: tuple[str, ...]) -> None:
    """Make ``proxy`` the Python face of a numba record type with ``fields`` (read and written in compiled code;
    Python sees none of them, but may set attributes of its own on an instance). The type is registered as
    ``proxy.record_type``."""

    class RecordType(types.StructRef):
        def preprocess_fields(self, fields):
            return tuple((name, types.unliteral(typ)) for name, typ in fields)

    # Importable as proxy.record_type: numba's cache pickles the type by reference, and a class pickled by
    # value would come back as a new, unregistered type whose fields compiled code cannot read.
    RecordType.__name__ = "record_type"
    RecordType.__qualname__ = f"{proxy.__qualname__}.record_type"
    RecordType.__module__ = proxy.__module__
    proxy.record_type = RecordType
    structref.register(RecordType)
    structref.define_proxy(proxy, RecordType, list(fields))


class PicklesWithoutRecords:
    """Mixin for a class holding numba records in the instance attributes named by ``_records``: pickling (and
    ``copy.deepcopy``) leaves those out, and the class rebuilds them on first use (``cached_property``, or an
    attribute whose class default is None)."""

    _records: tuple[str, ...] = ()

    def __getstate__(self) -> dict:
        return {name: value for name, value in self.__dict__.items() if name not in self._records}
