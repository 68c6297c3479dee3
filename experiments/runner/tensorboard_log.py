"""TensorBoard event files of a run folder (tensorboardX; no TensorFlow needed).

    writers = RunWriters(os.path.join(out, "tensorboard"), alphas, num_seeds)
    writers.scalars(rows)                       # rows of metrics.jsonl
    writers.image(alpha_index, seed, "goal_samples", image [H, W, 3] uint8, env_steps)
    writers.close()

One subfolder per run (`alpha=<a>_seed=<s>`), so TensorBoard overlays the runs; every
numeric field of a metrics row becomes a scalar of that run at step = env_steps (names as in
metrics.jsonl, `train/...` included). metrics.jsonl stays the source of truth: a resumed run
rewrites its event files from it.
"""

from __future__ import annotations

import os
import shutil

import numpy as np

from experiments.runner.videos import run_name

SKIPPED_FIELDS = ("chunk", "env_steps", "seed", "alpha", "evaluated")


class RunWriters:
    def __init__(self, folder: str, alphas, num_seeds: int, fresh: bool = True):
        from tensorboardX import SummaryWriter

        if fresh and os.path.isdir(folder):
            shutil.rmtree(folder)  # rebuilt from metrics.jsonl (a resumed run) or a new run
        self.folder, self.alphas = folder, [float(a) for a in alphas]
        self._writers = {(a, s): SummaryWriter(os.path.join(folder, run_name(alpha, s)), flush_secs=30)
                         for a, alpha in enumerate(self.alphas) for s in range(num_seeds)}

    def _writer(self, alpha: float, seed: int):
        return self._writers[(self.alphas.index(float(alpha)), int(seed))]

    def scalars(self, rows) -> None:
        for row in rows:
            writer = self._writer(row["alpha"], row["seed"])
            for name, value in row.items():
                if name in SKIPPED_FIELDS or isinstance(value, bool) or not isinstance(value, (int, float)):
                    continue
                writer.add_scalar(name, float(value), global_step=int(row["env_steps"]))

    def image(self, alpha_index: int, seed: int, tag: str, image: np.ndarray, env_steps: int) -> None:
        image = np.asarray(image)
        if image.ndim != 3 or image.shape[-1] != 3 or image.dtype != np.uint8:
            raise ValueError(f"{tag}: image {image.shape} {image.dtype}, need [H, W, 3] uint8")
        self._writers[(alpha_index, seed)].add_image(tag, image, global_step=int(env_steps), dataformats="HWC")

    def flush(self) -> None:
        for writer in self._writers.values():
            writer.flush()

    def close(self) -> None:
        for writer in self._writers.values():
            writer.close()


def read_scalars(run_folder: str) -> dict[str, list[tuple[int, float]]]:
    """The scalars of one run's event files: tag -> [(step, value), ...], read with
    tensorboardX's protocol messages from the TFRecord framing (length, CRC, record, CRC);
    for tests and scripts without TensorBoard installed."""
    import struct as binary

    from tensorboardX.proto import event_pb2 as events

    scalars: dict[str, list[tuple[int, float]]] = {}
    for name in sorted(os.listdir(run_folder)):
        if "tfevents" not in name:
            continue
        with open(os.path.join(run_folder, name), "rb") as f:
            data = f.read()
        offset = 0
        while offset + 12 <= len(data):
            (length,) = binary.unpack("<Q", data[offset:offset + 8])
            record = data[offset + 12:offset + 12 + length]
            offset += 12 + length + 4
            event = events.Event()
            event.ParseFromString(record)
            for value in event.summary.value:
                if value.HasField("simple_value"):
                    scalars.setdefault(value.tag, []).append((int(event.step), float(value.simple_value)))
    return scalars
