"""What a controller computed at its last step (:class:`Internals`), as plain attributes or as
views of a compiled step's record (:class:`RecordInternals`), and the controller attributes
kept in that record (:class:`RecordState`)."""

from __future__ import annotations

import numpy as np

from .free_energy import FreeEnergyTerms


class Internals:
    """What a controller computed at its last step (read-only for the caller): one flight's
    vectors, or (B, ...) arrays for a batch."""

    __slots__ = ("t_s", "t_act", "y", "belief", "prior", "predicted", "target", "error",
                 "a_bar", "command", "saturated", "_fe", "_C")

    def __init__(self):
        for cls in type(self).__mro__:   # a subclass's slots and these (``__slots__`` is the class's own)
            for name in getattr(cls, "__slots__", ()):
                if not isinstance(getattr(type(self), name, None), property):  # a record's view
                    setattr(self, name, None)

    @property
    def free_energy(self) -> FreeEnergyTerms | None:
        """The VFE and its terms at the last step (None for the classical controllers): floats
        for one flight, (B,) arrays for a batch."""
        fe = self._fe
        return None if fe is None else fe(self)

    @property
    def eps_obs(self) -> np.ndarray | None:
        """Sensory prediction error y - C x."""
        return None if self.belief is None else self.y - self.belief @ self._C.T

    def as_dict(self) -> dict:
        out = {name: getattr(self, name) for name in Internals.__slots__ if not name.startswith("_")}
        fe = self.free_energy
        out["free_energy"] = None if fe is None else fe.total
        return out


class RecordInternals(Internals):
    """Internals of a compiled step: views of its record ``_O`` (fresh every step, so a view
    kept from one step is not changed by the next), one flight's rows or the batch's."""

    __slots__ = ("_O", "_lay", "_one")

    def _get(self, name: str, width: int):
        a = self._lay[name]
        return self._O[0, a:a + width] if self._one else self._O[:, a:a + width]

    @property
    def free_energy(self) -> FreeEnergyTerms | None:
        if self._O is None:
            return None
        a = self._lay["fe"]
        if self._one:
            st, se, co = self._O[0, a:a + 3].tolist()
            return FreeEnergyTerms(st, se, co)
        return FreeEnergyTerms(self._O[:, a], self._O[:, a + 1], self._O[:, a + 2])


def _view(name: str, width: str):
    """A RecordInternals field: ``width`` names the model's size it spans (n, k, m, p, 2k)."""
    def get(self):
        if self._O is None:
            return None
        w = self._lay["_" + width]
        return self._get(name, w)
    return property(get)


for _name, _width in (("belief", "n"), ("prior", "n"), ("predicted", "n"), ("target", "2k"),
                      ("error", "2k"), ("a_bar", "m"), ("command", "m"), ("y", "p")):
    setattr(RecordInternals, _name, _view(_name, _width))


def _saturated(self):
    if self._O is None:
        return None
    col = self._O[:, self._lay["saturated"]]
    return bool(col[0]) if self._one else col != 0.0


RecordInternals.saturated = property(_saturated)


class RecordState:
    """A controller attribute kept in its last step record (``belief``, ``u``, ``t_prev``,
    ``_z_prev``) on the compiled path, a plain attribute on the others; settable either way."""

    def __init__(self, field: str, width: str | None, zero: bool = False):
        self.field, self.width, self.zero = field, width, zero

    def __set_name__(self, owner, name):
        self.name = "_plain_" + name

    def __get__(self, obj, owner=None):
        if obj is None:
            return self
        if obj._P is None:
            return obj.__dict__.get(self.name)
        O = obj._O
        if O is None:
            return np.zeros((obj.B, obj._lay["_" + self.width])) if self.zero else None
        a = obj._lay[self.field]
        if self.width is None:
            return float(O[0, a]) if obj.B == 1 and obj._single else O[:, a]
        return O[:, a:a + obj._lay["_" + self.width]]

    def __set__(self, obj, value):
        if obj._P is None:
            obj.__dict__[self.name] = value
            return
        if value is None:
            obj._O = None
            return
        if obj._O is None:
            obj._O = np.zeros((obj.B, obj._lay["width"]))
        a = obj._lay[self.field]
        if self.width is None:
            obj._O[:, a] = value
        else:
            obj._O[:, a:a + obj._lay["_" + self.width]] = value
