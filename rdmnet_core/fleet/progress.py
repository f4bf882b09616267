"""The progress bars of a batch (logs done, scans replayed), or warnings in the log when there are none."""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any, Dict, List

LOG = logging.getLogger("rdmnet.batch")


@dataclass
class _Progress:
    enabled: bool
    total_logs: int
    bars: List[Any] = field(default_factory=list)

    def __post_init__(self) -> None:
        if self.enabled:
            from tqdm import tqdm

            self.bars = [tqdm(total=self.total_logs, unit="log", desc="logs", position=0, dynamic_ncols=True),
                         tqdm(unit="scan", desc="scans", position=1, dynamic_ncols=True)]

    def scans(self, n: int = 1) -> None:
        if self.bars and n:
            self.bars[1].update(n)

    def log_done(self, row: Dict[str, Any]) -> None:
        if self.bars:
            self.bars[0].update(1)
            self.bars[0].set_postfix_str(f"{row['name']}: {row['status']}", refresh=True)

    def write(self, text: str) -> None:
        if self.bars:
            from tqdm import tqdm

            tqdm.write(text)
        else:
            LOG.warning("%s", text)

    def close(self) -> None:
        for bar in reversed(self.bars):
            bar.close()
