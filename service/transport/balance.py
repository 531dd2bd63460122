"""Rebalancing the tracker processes: which lane should hand a robot to which, from the share of their robots'
scans each lane dropped since the last check."""


def lane_to_relieve(received: list[int], dropped: list[int], members: list[int],
                    gap: float) -> tuple[int, int] | None:
    """(from, to): the lane whose robots dropped the largest share of the scans they received (since the last
    check) and the lane with the smallest share, when the shares differ by more than `gap` and the first lane has
    a robot to spare (two or more streaming, `members`); else None. A lane that received nothing dropped nothing."""
    rates = [d / r if r else 0.0 for r, d in zip(received, dropped)]
    worst = max(range(len(rates)), key=lambda k: (rates[k], members[k]))
    best = min(range(len(rates)), key=lambda k: (rates[k], members[k]))
    if worst == best or rates[worst] - rates[best] <= gap or members[worst] < 2:
        return None
    return worst, best
