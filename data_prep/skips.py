"""The skip policy for bad input: a source raises pipeline.errors.DataError for anything malformed, and
`SkipReport.handle` either re-raises it (`data.on_error=raise`) or records it (`skip`), so the manifest can say
what was dropped and why: a count per reason, and every dropped file or sample with its reason.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

from pipeline.config import OnError
from pipeline.errors import DataError


@dataclass
class SkipReport:
    on_error: OnError = OnError.skip
    counts: Counter = field(default_factory=Counter)
    # every drop, in the order met: {"reason", "message"}; the message names the file (or sample) and the field
    entries: list[dict[str, str]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.on_error = OnError(self.on_error)

    def handle(self, err: DataError) -> None:
        """Raise (on_error=raise) or record the error and let the caller drop the sample or file."""
        if self.on_error == "raise":
            raise err
        self.counts[err.reason] += 1
        self.entries.append({"reason": err.reason, "message": str(err)})

    def skip(self, reason: str, message: str = "") -> None:
        """A sample dropped by design (too short a track, ...), never an error; listed where `message` says which."""
        self.counts[reason] += 1
        if message:
            self.entries.append({"reason": reason, "message": message})

    def merge(self, other: SkipReport) -> None:
        """Add `other`'s drops after this report's (a work unit's report into the run's, in unit order)."""
        self.counts.update(other.counts)
        self.entries += other.entries

    def as_dict(self) -> dict:
        return {"counts": dict(sorted(self.counts.items())), "entries": list(self.entries)}
