"""The codec: every message validated, encoded and decoded from its one declaration.

Where things are:

* ``errors.py``: ``ProtoError``, the one error, and ``Reason``, its machine-readable ``reason``;
* ``kinds.py``: the field kinds (``Str``, ``Int``, ``Float``, ``Bool``, ``ListOf``, ``Json``,
  ``Record``, ``Bytes``), each a field's rules: its wire form and the one check of a value;
* ``arrays.py``: ``Floats``, float64 arrays as plain lists or typed binary maps;
* ``reader.py``: msgpack in (bytes to plain values, a duplicate key refused) and out (the encoder);
* ``message.py``: ``Message``, ``@message`` and ``wire``: a message's schema is its declaration.

This package must never unpickle, evaluate or import anything named by a payload, accept msgpack
extension types, or let any exception other than ``ProtoError`` out of ``decode``.
"""

from .arrays import Floats
from .errors import ProtoError, Reason
from .kinds import Bool, Bytes, Float, Int, Json, Kind, ListOf, Record, Str
from .message import Message, message, wire

__all__ = [
    "ProtoError", "Reason", "Kind", "Str", "Int", "Float", "Bool", "Floats", "ListOf", "Json", "Record", "Bytes",
    "Message", "message", "wire",
]
