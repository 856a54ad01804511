"""A restricted unpickler for the legacy dataset pickles (VOCAset ``templates.pkl``, ``raw_audio_fixed.pkl``,
``subj_seq_to_idx.pkl``, FLAME mask dictionaries).

``pickle.load`` runs arbitrary code named in the file (``os.system`` ...). :func:`load_pickle` only lets a
pickle rebuild numpy arrays, dtypes and scalars and the plain builtin containers; anything else raises
:class:`~scantalk.errors.DataError` naming the file and the refused global. Python-2 pickles (VOCAset was
written with Python 2) are read with ``encoding="latin1"``, which is what numpy needs for their array bytes.
"""

from __future__ import annotations

import _compat_pickle
import io
import pickle
from pathlib import Path
from typing import Any

from scantalk.errors import DataError

__all__ = ["load_pickle", "loads_pickle", "RestrictedUnpickler", "ALLOWED_GLOBALS"]

#: (module, name) pairs a dataset pickle may reference. numpy moved ``numpy.core`` to ``numpy._core`` in 2.0;
#: both spellings appear in the wild.
ALLOWED_GLOBALS: frozenset[tuple[str, str]] = frozenset(
    {(mod, name) for mod in ("numpy.core.multiarray", "numpy._core.multiarray") for name in ("_reconstruct", "scalar")}
    | {
        ("numpy", "ndarray"),
        ("numpy", "dtype"),
        ("numpy.core.numeric", "_frombuffer"),
        ("numpy._core.numeric", "_frombuffer"),
        ("builtins", "dict"),
        ("builtins", "list"),
        ("builtins", "tuple"),
        ("builtins", "set"),
        ("builtins", "frozenset"),
        ("builtins", "bytearray"),
        ("builtins", "slice"),
        ("builtins", "complex"),
        ("collections", "OrderedDict"),
        # protocol-2 pickles written by Python 3 rebuild `bytes` with _codecs.encode(str, "latin1") (a pure
        # text-codec call, also allowed by torch.load(weights_only=True))
        ("_codecs", "encode"),
    }
)


class RestrictedUnpickler(pickle.Unpickler):
    """An Unpickler whose ``find_class`` only resolves :data:`ALLOWED_GLOBALS`."""

    def __init__(self, file: Any, *, source: str = "<bytes>", **kwargs: Any) -> None:
        super().__init__(file, **kwargs)
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        # Python 2 pickles name builtins as __builtin__ etc.: map them the way pickle's fix_imports does.
        if (module, name) in _compat_pickle.NAME_MAPPING:
            module, name = _compat_pickle.NAME_MAPPING[(module, name)]
        elif module in _compat_pickle.IMPORT_MAPPING:
            module = _compat_pickle.IMPORT_MAPPING[module]
        if (module, name) in ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise DataError(
            f"{self._source}: refused to unpickle the global {module}.{name}: dataset pickles may only contain "
            "numpy arrays and plain containers (the file may be malicious or not a dataset file)"
        )


def loads_pickle(data: bytes, *, source: str = "<bytes>") -> Any:
    """Unpickle ``data`` with the restricted unpickler (numpy arrays and builtin containers only).

    Raises:
        DataError: a refused global, or bytes that are not a valid pickle.
    """
    try:
        return RestrictedUnpickler(io.BytesIO(data), source=source, encoding="latin1").load()
    except DataError:
        raise
    except Exception as exc:
        raise DataError(f"{source}: not a readable pickle ({type(exc).__name__}: {exc})") from exc


def load_pickle(path: str | Path) -> Any:
    """Read a legacy dataset pickle safely (see :func:`loads_pickle`).

    Raises:
        DataError: missing file, refused global or corrupt pickle, naming the file.
    """
    p = Path(path)
    if not p.is_file():
        raise DataError(f"{p}: no such file")
    return loads_pickle(p.read_bytes(), source=str(p))
