"""``LabelService``: what the label router reaches through ``app.state.labels`` (one per console).

It holds the label store, the model registry and trainer, the live segmenter switch, the frames captured for
labelling and the pool of frames "suggest" chooses from:

- **captures**: a frame taken from the loop (the newest, or one of the pool) to label: its rectified left image
  (the pipeline's ``plain_left``, working resolution), the segmenter's mask of it (the assisted fill's optional
  start), the source spec, frame id and times. Kept in memory (the last 32) until saved.
- **pool**: an observer of the loop keeps up to ``[labels] pool_frames`` frames the console has shown, the most
  unlike each other (a new frame replaces the pool's most redundant one when it is farther from the pool than
  that one), with their embeddings (``pipeline/tools/label/suggest.py``); once full, it weighs a new frame at
  most every ``[labels] pool_every_s`` (30 near-duplicate frames a second cost ~10 % of the console's CPU).
  "Suggest" ranks them by distance to the labelled frames.
"""

from __future__ import annotations

import collections
import datetime as _dt
import secrets
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.perception.segmentation import SegmentationConfig
from pipeline.tools.label.masks import label_key
from pipeline.tools.label.suggest import distances, embed, suggest
from server.labels.live import SegmenterSwitch, SwapError
from server.labels.models import ModelRegistry, Trainer
from server.labels.store import LabelStore

MAX_CAPTURES = 32


@dataclass
class Capture:
    id: str
    image: np.ndarray
    """(h, w, 3) uint8 BGR rectified left image (working resolution)."""
    prior: np.ndarray | None
    """(h, w) bool: the live segmenter's mask of this frame (None when the pipeline gave none)."""
    source: str | None
    frame_id: int
    stamp_s: float
    wall_s: float
    embedding: np.ndarray = field(repr=False, default=None)

    @property
    def key(self) -> str:
        return label_key(self.source, self.frame_id)

    def meta(self) -> dict[str, Any]:
        return {"source": self.source, "frame_id": self.frame_id, "stamp_s": self.stamp_s,
                "time": _dt.datetime.fromtimestamp(self.wall_s, _dt.timezone.utc).isoformat(timespec="milliseconds")}

    def describe(self) -> dict[str, Any]:
        h, w = self.image.shape[:2]
        return {"capture": self.id, "key": self.key, "width": w, "height": h, "has_prior": self.prior is not None,
                **self.meta()}


def _capture_from(result: Any, source: str | None, wall_s: float) -> Capture | None:
    img = getattr(result, "plain_left", None)
    if img is None or not isinstance(img, np.ndarray) or img.ndim != 3:
        return None
    prior = getattr(result, "vessel_mask", None)
    if prior is not None and (not isinstance(prior, np.ndarray) or prior.shape != img.shape[:2]):
        prior = None
    return Capture(id=secrets.token_hex(6), image=np.ascontiguousarray(img), prior=None if prior is None else prior.astype(bool),
                   source=source, frame_id=int(getattr(result, "seq", 0)), stamp_s=float(getattr(result, "stamp_s", 0.0)),
                   wall_s=wall_s, embedding=embed(img))


class LabelService:
    def __init__(self, cfg: Any, loop: Any) -> None:
        self.cfg = cfg
        self.settings = cfg.labels
        self.loop = loop
        self.store = LabelStore(self.settings.root)
        self.registry = ModelRegistry(self.settings.models)
        self.trainer = Trainer(self.store, self.registry, self.settings)
        self.switch = SegmenterSwitch(loop, cfg)
        self._lock = threading.RLock()
        self.captures: collections.OrderedDict[str, Capture] = collections.OrderedDict()
        self.pool: list[Capture] = []
        self._pool_seen: set[tuple[str | None, int]] = set()
        self._pool_weighed_s = -np.inf
        """Monotonic time of the last full-pool replacement check (``[labels] pool_every_s``)."""
        self._embeddings: dict[str, np.ndarray] = {}
        self.startup_note: str | None = None
        if hasattr(loop, "add_observer"):
            loop.add_observer(self._observe, name="labels-pool")

    # ------------------------------------------------------------------ start-up
    def apply_active(self) -> None:
        """Put the model last "used" back in use (``[labels] apply_active``); on failure keep the configured
        segmenter and say why in ``startup_note``."""
        if not self.settings.apply_active:
            return
        rec = self.registry.active()
        if not rec or rec.get("name") in (None, "config"):
            return
        try:
            if rec.get("method") == "colour":
                seg_cfg = SegmentationConfig.model_validate(rec["segmentation"])
                self.switch.use(seg_cfg, name=rec.get("name", "colour-picker"), info={"restored": True})
            else:
                self.use_model(rec["name"], persist=False)
            self.startup_note = f"restored segmenter {rec.get('name')} from {self.registry.root / 'active.json'}"
        except (KeyError, ValueError, SwapError) as exc:
            self.startup_note = f"kept the configured segmenter: could not restore {rec.get('name')}: {exc}"

    def close(self) -> None:
        self.trainer.close()

    # ------------------------------------------------------------------ frames
    def _observe(self, result: Any) -> None:
        """Loop observer (its own thread, newest frame only): keep a diverse pool of frames for "suggest"."""
        source = getattr(self.loop, "source_spec", None)
        ident = (source, int(getattr(result, "seq", 0)))
        if ident in self._pool_seen:
            return
        if getattr(result, "vessel_mask", None) is None and getattr(result, "perception_seq", None) not in (None, ident[1]):
            return  # presented against an earlier frame's perception: no mask of its own to offer as a prior
        limit = max(1, int(self.settings.pool_frames))
        now = time.monotonic()
        if len(self.pool) >= limit and now - self._pool_weighed_s < float(self.settings.pool_every_s):
            return
        cap = _capture_from(result, source, time.time())
        if cap is None:
            return
        with self._lock:
            self._pool_seen.add(ident)
            if len(self._pool_seen) > 100_000:
                self._pool_seen.clear()
            if len(self.pool) < limit:
                self.pool.append(cap)
                if len(self.pool) == limit:
                    self._pool_weighed_s = now
                return
            self._pool_weighed_s = now
            emb = np.stack([c.embedding for c in self.pool])
            d = distances(emb, emb)
            np.fill_diagonal(d, np.inf)
            nn = d.min(1)
            worst = int(np.argmin(nn))
            new_nn = float(distances(cap.embedding[None], emb).min())
            if new_nn > nn[worst]:
                self.pool[worst] = cap

    def _remember(self, cap: Capture) -> Capture:
        with self._lock:
            self.captures[cap.id] = cap
            while len(self.captures) > MAX_CAPTURES:
                self.captures.popitem(last=False)
        return cap

    def capture_latest(self) -> Capture:
        # The newest frame that carries its own segmenter mask when there is one from the last second (presenting
        # every frame, most frames carry none, and a capture must not pair one frame's image with another's
        # mask), else the newest frame.
        latest = getattr(self.loop, "latest", None)
        perceived = getattr(self.loop, "latest_perceived", None)
        if perceived is not None and latest is not None and latest.capture_wall_s - perceived.capture_wall_s <= 1.0:
            latest = perceived
        if latest is None:
            raise LookupError("no frame yet: the source has delivered nothing")
        cap = _capture_from(latest.result, getattr(self.loop, "source_spec", None), latest.capture_wall_s)
        if cap is None:
            raise LookupError("the newest frame has no left image (LEFT_MISSING or a corrupt frame)")
        return self._remember(cap)

    def capture_pool(self, pool_id: str) -> Capture:
        with self._lock:
            for c in self.pool:
                if c.id == pool_id:
                    return self._remember(c)
        raise LookupError(f"no pool frame {pool_id!r} (the pool changes as frames come; ask /api/labels/suggest again)")

    def capture(self, capture_id: str) -> Capture:
        with self._lock:
            cap = self.captures.get(capture_id)
        if cap is None:
            raise LookupError(f"no capture {capture_id!r} (captures are kept in memory: the last {MAX_CAPTURES})")
        return cap

    def suggestions(self, n: int = 6) -> list[dict[str, Any]]:
        with self._lock:
            pool = list(self.pool)
        labelled_keys = set(self.store.keys())
        labelled = [self._embedding_of(k) for k in labelled_keys]
        labelled = [e for e in labelled if e is not None]
        candidates = [c for c in pool if c.key not in labelled_keys]
        picks = suggest([c.embedding for c in candidates], labelled, n)
        return [{**candidates[i].describe(), "pool": candidates[i].id, "distance": round(dist, 4)} for i, dist in picks]

    def _embedding_of(self, key: str) -> np.ndarray | None:
        e = self._embeddings.get(key)
        if e is None:
            try:
                img, _ = self.store.read(key)
                e = embed(img)
                self._embeddings[key] = e
            except Exception:
                return None
        return e

    def forget_embedding(self, key: str) -> None:
        self._embeddings.pop(key, None)

    # ------------------------------------------------------------------ models
    def current_weights(self) -> Path:
        """The weights a fine-tune starts from: the live UNet's, else the configured UNet's."""
        from pipeline.perception.unet_segmenter import DEFAULT_WEIGHTS, resolve_weights

        cur = self.switch.current()
        seg_cfg = cur.cfg if cur is not None else self.cfg.segmentation
        if seg_cfg.method != "unet":
            seg_cfg = self.cfg.segmentation
        w = seg_cfg.unet_weights
        return resolve_weights(w) if w else DEFAULT_WEIGHTS

    def start_training(self, *, epochs: int | None = None) -> dict[str, Any]:
        return self.trainer.start(init_weights=self.current_weights(), epochs=epochs)

    def use_model(self, model_id: str, *, persist: bool = True) -> dict[str, Any]:
        weights = self.registry.weights(model_id)
        info = self.registry.info(model_id)
        base = self.cfg.segmentation
        seg_cfg = base.model_copy(update={"method": "unet", "unet_weights": str(weights.resolve())})
        desc = self.switch.use(seg_cfg, name=model_id, info={
            "model": model_id, "labels": info.get("labels", []), "label_count": info.get("label_count"),
            "command": info.get("command"), "val_dice": (info.get("figures") or {}).get("best_val_dice"),
            "registry": str(self.registry.path(model_id).resolve())})
        if persist:
            self.registry.set_active({"name": model_id, "method": "unet", "weights": str(weights.resolve())})
        return desc

    def revert(self) -> dict[str, Any]:
        desc = self.switch.revert()
        rec = {"name": desc.get("name"), "method": desc.get("method")}
        if desc.get("method") == "colour":
            cur = self.switch.current()
            rec["segmentation"] = cur.cfg.model_dump(mode="json")
        self.registry.set_active(rec if desc.get("name") != "config" else None)
        return desc

    def use_colour(self, thresholds: dict[str, Any]) -> dict[str, Any]:
        base = self.switch.current()
        seg = (base.cfg if base is not None else self.cfg.segmentation).model_copy(update={
            "method": "colour", "hue_ranges": [tuple(r) for r in thresholds["hue_ranges"]],
            "min_saturation": thresholds["min_saturation"], "min_value": thresholds["min_value"]})
        seg = SegmentationConfig.model_validate(seg.model_dump())
        desc = self.switch.use(seg, name="colour-picker", info={"picked": thresholds})
        self.registry.set_active({"name": "colour-picker", "method": "colour", "segmentation": seg.model_dump(mode="json")})
        return desc
