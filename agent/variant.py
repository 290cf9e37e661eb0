"""Which layers of the method a variant runs, derived once from its name (the parts never compare names)."""

from __future__ import annotations

from dataclasses import dataclass

from voronav.world.messages import Variant


@dataclass(frozen=True)
class VariantFlags:
    """The layers of one variant (see :class:`voronav.world.messages.Variant` for what each name means)."""

    name: Variant
    bvc: bool  # follow the path only inside the Buffered Voronoi Cell; plan around parked robots; resolve deadlocks
    lag_aware: bool  # the cell's buffer grows with the age of each neighbour's beacon (else one tick)
    congestion: bool  # congestion replanning (Algorithm 2)
    corridors: bool  # corridor reservation (Section V)
    orca: bool  # the ORCA baseline instead of the cell
    commit: bool = False  # committed runs: announce the next seconds of motion, keep to them (agent/commit.py)
    keep: bool = False  # commit: the robot keeps to the runs it announced (off: they are forecasts only)
    predict: bool = False  # commit: receivers place a neighbour on its run (off: the lag-aware buffer)

    @staticmethod
    def of(name: str, *, lag_aware: bool = True) -> VariantFlags:
        """The flags of variant ``name``; ``lag_aware`` False turns the lag-aware buffer off where the variant
        has it. ValueError naming the known variants for an unknown name."""
        try:
            v = Variant(name)
        except ValueError:
            raise ValueError(f"unknown variant {name!r}; known: {', '.join(Variant)}") from None
        layered = (Variant.INDEPENDENT, Variant.BVC, Variant.BVC_LAG, Variant.CONGESTION, Variant.FULL,
                   Variant.COMMIT)
        ablations = {Variant.COMMIT_NOKEEP: (False, True), Variant.COMMIT_NOPREDICT: (True, False)}
        base = Variant.COMMIT if v in ablations else v  # an ablation has every layer of commit
        depth = layered.index(base) if base in layered else -1
        keep, predict = ablations.get(v, (True, True))
        return VariantFlags(name=v, bvc=depth >= 1, lag_aware=lag_aware and depth >= 2,
                            congestion=depth >= 3, corridors=depth >= 4, orca=v is Variant.ORCA,
                            commit=depth >= 5, keep=depth >= 5 and keep, predict=depth >= 5 and predict)
