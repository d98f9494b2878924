"""The results of a run: episodes, per-instance metrics and per-label summaries (mean ± SD across seeds)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

from sb3_guider.evaluation.methods import MethodSpec
from sb3_guider.evaluation.metrics import METRICS, EpisodeRecord, Summary, condition_metrics, summarise
from sb3_guider.evaluation.protocol import Protocol


@dataclass(frozen=True)
class EvaluationResults:
    """
    What :func:`~sb3_guider.evaluation.evaluate` returns.

    :param protocol: The protocol that was run.
    :param specs: The method instances, in the order given.
    :param episodes: Every episode, sorted by (method, condition, trial) in protocol order.
    :param complete: Whether every unit of the run has finished (false after ``max_units`` stopped it).
    :param spec_keys: The specs' keys (:attr:`MethodSpec.key`) when the episodes were put together; empty: taken on
        first use. A key reads the files a spec names, which may change or move after the evaluation.
    """

    protocol: Protocol
    specs: tuple[MethodSpec, ...]
    episodes: tuple[EpisodeRecord, ...]
    complete: bool = True
    spec_keys: tuple[str, ...] = ()

    @classmethod
    def build(
        cls, protocol: Protocol, specs: Sequence[MethodSpec], episodes: Sequence[EpisodeRecord], complete: bool = True
    ) -> EvaluationResults:
        """
        Sort the episodes into a canonical order (independent of worker count and finishing order).

        :param protocol: The protocol.
        :param specs: The method instances.
        :param episodes: Their episodes, in any order.
        :param complete: Whether all units finished.
        """
        keys = tuple(s.key for s in specs)
        spec_order = {key: i for i, key in enumerate(keys)}
        strangers = {e.label for e in episodes if e.method not in spec_order}
        if strangers:
            raise ValueError(
                f"episodes of {sorted(strangers)} belong to none of the method specs: a file a spec names (checkpoint, "
                "program) changed while it was evaluated; evaluate again"
            )
        condition_order = {c.name: i for i, c in enumerate(protocol.conditions)}
        ordered = sorted(episodes, key=lambda e: (spec_order[e.method], condition_order[e.condition], e.trial))
        return cls(protocol, tuple(specs), tuple(ordered), complete, keys)

    @property
    def labels(self) -> list[str]:
        """Method labels (table rows), in the order first given."""
        return list(dict.fromkeys(s.display for s in self.specs))

    def episodes_of(self, spec: MethodSpec, condition: str | None = None) -> list[EpisodeRecord]:
        """
        The episodes of one method instance.

        :param spec: The instance.
        :param condition: A condition name, or ``None`` for the whole protocol.
        """
        return list(self._episodes_by_instance.get((self._key(spec), condition), ()))

    @cached_property
    def _spec_keys(self) -> tuple[str, ...]:
        return self.spec_keys or tuple(s.key for s in self.specs)

    def _key(self, spec: MethodSpec) -> str:
        """The key ``spec`` had when these results were put together (its key now if it is not one of the specs)."""
        for own, key in zip(self.specs, self._spec_keys, strict=True):
            if own is spec or own == spec:
                return key
        return spec.key

    @cached_property
    def _episodes_by_instance(self) -> dict[tuple[str, str | None], list[EpisodeRecord]]:
        # (method key, condition or None for all) -> episodes in canonical order: tables and figures ask for the same
        # slices hundreds of times, and a scan of every episode each time grows with methods x seeds x trials
        index: dict[tuple[str, str | None], list[EpisodeRecord]] = {}
        for episode in self.episodes:
            index.setdefault((episode.method, episode.condition), []).append(episode)
            index.setdefault((episode.method, None), []).append(episode)
        return index

    @cached_property
    def _metrics_by_instance(self) -> dict[tuple[str, str | None], dict[str, float]]:
        return {}  # filled by metrics(); the episodes never change

    def metrics(self, spec: MethodSpec, condition: str | None = None) -> dict[str, float]:
        """
        Metrics of one method instance (see :func:`~sb3_guider.evaluation.metrics.condition_metrics`).

        :param spec: The instance.
        :param condition: A condition name, or ``None``: pooled over every episode of the protocol.
        """
        key = (self._key(spec), condition)
        if key not in self._metrics_by_instance:
            self._metrics_by_instance[key] = condition_metrics(self.episodes_of(spec, condition))
        return dict(self._metrics_by_instance[key])

    def summary(self, label: str, condition: str | None = None) -> dict[str, Summary]:
        """
        Metrics of a label: mean ± SD across its instances (training seeds).

        :param label: Method label.
        :param condition: A condition name, or ``None`` for the whole protocol.
        """
        per_instance = [
            self.metrics(s, condition)
            for s in self.specs
            if s.display == label and (self._key(s), condition) in self._episodes_by_instance
        ]
        return {m: summarise(values[m] for values in per_instance) for m in METRICS}

    def condition_rows(self) -> list[dict[str, Any]]:
        """Flat rows ``label, condition, robots, <metric>_mean, <metric>_sd, seeds`` per (label, condition) and overall."""
        rows = []
        for label in self.labels:
            for condition in [*self.protocol.conditions, None]:
                name = None if condition is None else condition.name
                summary = self.summary(label, name)
                row: dict[str, Any] = {
                    "method": label,
                    "condition": "all" if condition is None else condition.name,
                    "robots": "" if condition is None else condition.robots,
                    "seeds": summary["tsr"].n,
                }
                for metric, value in summary.items():
                    row[f"{metric}_mean"] = value.mean
                    row[f"{metric}_sd"] = value.sd
                rows.append(row)
        return rows
