"""Validated chunk transitions into the replay buffers: every one into `online`, intervention ones
(and rows the client marks `demo`, e.g. its fastest successful episodes) also into `demo`,
idempotent per client-supplied transition id.

Each buffer write is one atomic Redis script call (see `services.store.replay`), after every
check has passed. The demo write goes first: if Redis fails between the two calls the request
fails (503), and the client's retry with the same ids completes what is missing while the ids
keep anything already written from being written twice. A write past Redis's memory budget
raises `ReplayMemoryError` (a 507) and writes nothing of that call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.store import MixedSampler, ReplayBuffer


@dataclass(frozen=True)
class IngestResult:
    accepted: int  # new transitions written to the online buffer
    duplicates: int  # skipped because their id was already ingested
    demo_accepted: int
    online_size: int
    demo_size: int

    def to_dict(self) -> dict:
        return {
            "accepted": self.accepted, "duplicates": self.duplicates, "demo_accepted": self.demo_accepted,
            "online_size": self.online_size, "demo_size": self.demo_size,
        }  # fmt: skip


class TransitionSink:
    def __init__(self, online: ReplayBuffer, demo: ReplayBuffer) -> None:
        self.online = online
        self.demo = demo
        self._pair = MixedSampler(online, demo)  # reads both counters in one round trip

    def write(
        self, fields: dict[str, np.ndarray], ids: list[str] | None, demo: np.ndarray | None = None
    ) -> IngestResult:
        keep = fields["intervention"] if demo is None else fields["intervention"] | demo
        human = np.flatnonzero(keep)
        demo_new = 0
        if len(human):
            part = {k: v[human] for k, v in fields.items()}
            if ids is None:
                self.demo.add(part)
                demo_new = len(human)
            else:
                demo_new = sum(self.demo.add_many_idempotent([ids[i] for i in human], part))
        if ids is None:
            self.online.add(fields)
            accepted, duplicates = len(fields["intervention"]), 0
        else:
            flags = self.online.add_many_idempotent(ids, fields)
            accepted = sum(flags)
            duplicates = len(flags) - accepted
        online, demo_inserts = self._pair.inserts()
        return IngestResult(accepted, duplicates, demo_new, min(online, self.online.capacity),
                            min(demo_inserts, self.demo.capacity))  # fmt: skip
