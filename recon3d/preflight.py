"""Pre-flight check of a trial against a marker map: which map markers the trial provides."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from .exceptions import TrialError, suggest
from .trial import Trial

_LIST_MAX = 12


@dataclass(frozen=True)
class MarkerMatch:
    """How the markers of a map map onto the columns of a trial.

    Attributes:
        names: the map's marker names, in map order.
        columns: for each map marker, the trial column index, or None when the trial lacks it.
        missing: map markers the trial lacks (treated as always missing).
        unused: trial labels no map marker uses (ignored).
        duplicates: map markers left unmatched because several trial labels could be them
            (labels equal up to case, or renamed ``<name>_1``, ``<name>_2`` by the reader).
        suggestions: missing map marker → ``" (did you mean A, B?)"`` for close trial labels.
        visible_counts: for each map marker, the number of frames in which it is visible.
        n_frames: number of frames of the trial.
        trial_source: the trial's path, for messages.
    """

    names: tuple[str, ...]
    columns: tuple[int | None, ...]
    missing: tuple[str, ...]
    unused: tuple[str, ...]
    duplicates: dict[str, tuple[str, ...]]
    suggestions: dict[str, str]
    visible_counts: tuple[int, ...]
    n_frames: int
    trial_source: str = ""

    @property
    def matched(self) -> tuple[str, ...]:
        """Map markers found in the trial, in map order."""
        return tuple(n for n, c in zip(self.names, self.columns, strict=True) if c is not None)

    def format(self) -> str:
        """A short multi-line human report."""
        lines = [f"markers: {len(self.matched)} of {len(self.names)} map markers in the trial"]
        if self.missing:
            shown = [f"{n}{self.suggestions.get(n, '')}" for n in self.missing]
            lines.append(f"missing (treated as always missing): {_clip(shown)}")
        for name, labels in self.duplicates.items():
            lines.append(f"ambiguous: {name} could be any of {', '.join(labels)}")
        never = [n for n, c, k in self._rows() if c is not None and k == 0]
        if never:
            lines.append(f"never visible: {_clip(never)}")
        sparse = [
            f"{n} ({100 * k / self.n_frames:.0f} %)"
            for n, c, k in self._rows()
            if c is not None and 0 < k < 0.5 * self.n_frames
        ]
        if sparse:
            lines.append(f"visible in under half of the frames: {_clip(sparse)}")
        if self.unused:
            lines.append(f"unused trial markers (ignored): {_clip(list(self.unused))}")
        return "\n".join(lines)

    def _rows(self) -> Iterator[tuple[str, int | None, int]]:
        """(name, column, visible frames) for each map marker."""
        return zip(self.names, self.columns, self.visible_counts, strict=True)


def _clip(items: list[str]) -> str:
    """Join at most ``_LIST_MAX`` items, then say how many more there are."""
    more = len(items) - _LIST_MAX
    return ", ".join(items[:_LIST_MAX]) + (f", … and {more} more" if more > 0 else "")


def match_markers(map_names: Sequence[str], trial: Trial) -> MarkerMatch:
    """Match map markers to trial labels: exact names first, then case-insensitive ones."""
    exact = {label: i for i, label in enumerate(trial.labels)}
    columns: dict[str, int | None] = {name: exact.get(name) for name in map_names}
    taken = {i for i in columns.values() if i is not None}
    by_case: dict[str, list[int]] = {}
    for i, label in enumerate(trial.labels):
        if i not in taken:
            by_case.setdefault(label.casefold(), []).append(i)
    renamed = trial.meta.get("duplicates", {})
    duplicates: dict[str, tuple[str, ...]] = {}
    for name in map_names:
        if columns[name] is not None:
            continue
        candidates = [i for i in by_case.get(name.casefold(), []) if i not in taken]
        if len(candidates) == 1:
            columns[name] = candidates[0]
            taken.add(candidates[0])
        elif candidates:
            duplicates[name] = tuple(trial.labels[i] for i in candidates)
        elif name in renamed:
            duplicates[name] = tuple(renamed[name])
    cols = tuple(columns[name] for name in map_names)
    missing = tuple(name for name, c in zip(map_names, cols, strict=True) if c is None)
    visible = np.isfinite(trial.positions).all(axis=2).sum(axis=0)
    return MarkerMatch(
        names=tuple(map_names),
        columns=cols,
        missing=missing,
        unused=tuple(label for i, label in enumerate(trial.labels) if i not in taken),
        duplicates=duplicates,
        suggestions={n: s for n in missing if (s := suggest(n, trial.labels))},
        visible_counts=tuple(0 if c is None else int(visible[c]) for c in cols),
        n_frames=trial.n_frames,
        trial_source=trial.source,
    )


def require_markers(match: MarkerMatch, map_source: str) -> MarkerMatch:
    """Return ``match``; raise ``TrialError`` if the trial gives no usable marker of the map."""
    if not match.matched:
        hint = next(iter(match.suggestions.values()), "")
        raise TrialError(
            f"no marker in common between map {map_source} and trial {match.trial_source}{hint}",
            str(match.trial_source)
        )
    if not any(match.visible_counts):
        raise TrialError(
            f"{match.trial_source}: contains no visible marker of map {map_source} "
            f"({len(match.matched)} matched markers are missing in every frame)",
            str(match.trial_source)
        )
    return match
