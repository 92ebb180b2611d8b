"""The pool of controller slots: which AV each controller node drives.

A slot is bound to one AV for that AV's whole life on the road and freed when it leaves. New AVs
take the lowest free slot, in the order the scenario lists them (closest to the exit first), so
the binding is a deterministic function of the traffic. When every slot is taken, further AVs
stay unbound: SUMO's IDM drives them, and they are counted. A slot whose controller died is taken
out of service: its AV rebinds to a free slot at the next update (or goes to IDM), and the slot
takes AVs again once it is put back.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class SlotPool:
    size: int
    bound: dict[int, str] = field(default_factory=dict)  # slot -> vehicle id
    unbound: list[str] = field(default_factory=list)     # AVs present with no slot this step
    ever_unbound: set[str] = field(default_factory=set)  # AVs that spent any step without a slot
    out: set[int] = field(default_factory=set)            # slots out of service (dead controller)

    def __post_init__(self):
        if not (isinstance(self.size, int) and self.size >= 0):
            raise ValueError(f"pool size must be a non-negative integer, got {self.size!r}")

    def update(self, av_ids: list[str]) -> None:
        """Release slots of AVs that left, bind new AVs to free slots."""
        present = set(av_ids)
        self.bound = {s: v for s, v in self.bound.items() if v in present}
        taken = set(self.bound.values())
        free = iter([s for s in range(self.size) if s not in self.bound and s not in self.out])
        self.unbound = []
        for vid in av_ids:
            if vid in taken:
                continue
            slot = next(free, None)
            if slot is None:
                self.unbound.append(vid)
                self.ever_unbound.add(vid)
            else:
                self.bound[slot] = vid
        self.bound = dict(sorted(self.bound.items()))

    def take_out(self, slot: int) -> str | None:
        """Put ``slot`` out of service; returns the AV it drove, which the next update rebinds."""
        self.out.add(slot)
        return self.bound.pop(slot, None)

    def put_back(self, slot: int) -> None:
        self.out.discard(slot)

    def reset(self) -> None:
        self.bound.clear()
        self.unbound.clear()
        self.ever_unbound.clear()
