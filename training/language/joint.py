"""The joint language-shape model of Cohen et al. (2019), section IV-C, and its training loop.

Two branches map into one 64-d space where cosine similarity says how well a sentence fits an
object::

    object input -> 256 (LeakyReLU 0.2) -> 64        + 6 attribute logits from the 256
    sentence     -> 256 (LeakyReLU 0.2) -> 64        + 6 attribute logits from the 256

so either modality alone yields an embedding and attribute predictions. The object input is a
BEO coefficient vector (standardised with training statistics) or, for the monolithic baseline,
a preprocessed depth image through HBEONet's convolutional trunk. The sentence input is the
mean of word embeddings fine-tuned with the model (the paper's), or a frozen MiniLM sentence
embedding.

Losses: the paper's cosine embedding loss over matched and unmatched (sentence, object) pairs
in equal numbers (for the monolithic CNN the unmatched image is another item's of the same batch,
which halves its convolutions), or (beyond the paper) a symmetric in-batch InfoNCE whose batches pair each
object with its nearest neighbour, so the negatives are the look-alikes a description must tell
apart. Either is added to binary cross-entropy on the attribute targets (binarized labels, or
rescaled mean ratings) from both branches.
Adam; the weights of the epoch with the lowest dev loss are kept (dev split only).
"""
from __future__ import annotations

import copy
import math
import os
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from training.config import GroundingConfig
from training.language.minilm import DIM as MINILM_DIM
from training.language.minilm import SentenceVectors
from training.language.text import Vocabulary, build_vocabulary

FORMAT = "grounding/1"


@dataclass
class GroundingData:
    """Sentences and object inputs of one split, both pointing at object rows.

    ``texts[i]`` describes object ``text_object[i]``; ``inputs[j]`` (a BEO vector or a
    preprocessed depth image) shows object ``input_object[j]``; ``labels`` is
    (n_objects, n_attributes) attribute targets in [0, 1] -- binarized labels (NaN where a tie
    was dropped) or soft ones (mean ratings rescaled) -- for the attribute heads' BCE.
    """
    texts: list[str]
    text_object: np.ndarray
    inputs: np.ndarray
    input_object: np.ndarray
    labels: np.ndarray

    def __post_init__(self):
        self.text_object = np.asarray(self.text_object, dtype=np.int64)
        self.input_object = np.asarray(self.input_object, dtype=np.int64)
        if len(self.texts) != len(self.text_object) or len(self.inputs) != len(self.input_object):
            raise ValueError("texts/text_object and inputs/input_object must have equal lengths")
        have = set(self.input_object.tolist())
        keep = np.array([o in have for o in self.text_object], dtype=bool)
        if not keep.all():  # a sentence whose object has no input cannot be paired
            self.texts = [t for t, k in zip(self.texts, keep) if k]
            self.text_object = self.text_object[keep]
        if len(self.texts) == 0:
            raise ValueError("no sentence has an object input to pair with")


class WordMean(nn.Module):
    """Mean of (fine-tuned) word embeddings over a sentence's tokens; row 0 pads."""

    def __init__(self, table: np.ndarray):
        super().__init__()
        self.table = nn.Embedding.from_pretrained(torch.from_numpy(table), freeze=False,
                                                  padding_idx=0)
        self.dim = table.shape[1]

    def forward(self, ids: torch.Tensor) -> torch.Tensor:
        mask = (ids != 0).unsqueeze(-1).float()
        return (self.table(ids) * mask).sum(1) / mask.sum(1).clamp(min=1.0)


class Branch(nn.Module):
    """input -> trunk -> hidden (LeakyReLU) -> (embedding, attribute logits)."""

    def __init__(self, trunk: nn.Module, in_dim: int, hidden: int, embed: int, n_attr: int,
                 slope: float, dropout: float):
        super().__init__()
        self.trunk = trunk
        self.hidden = nn.Sequential(nn.Linear(in_dim, hidden), nn.LeakyReLU(slope),
                                    nn.Dropout(dropout))
        self.embed = nn.Linear(hidden, embed)
        self.attr = nn.Linear(hidden, n_attr)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.hidden(self.trunk(x))
        return self.embed(h), self.attr(h)


class Standardize(nn.Module):
    def __init__(self, mean: np.ndarray, std: np.ndarray):
        super().__init__()
        self.register_buffer("mean", torch.as_tensor(mean, dtype=torch.float32))
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


class GroundingModel:
    """Sentence/object embeddings in one space; scikit-learn habits (fit, fitted ``_`` state).

    ``object_input="vector"`` is the paper's model over BEO vectors; ``"image"`` is the
    monolithic baseline, a CNN (HBEONet's trunk, ``cnn`` an ``HBEONetConfig``) from depth.
    """

    def __init__(self, config: GroundingConfig | None = None, *, encoder: str = "wordmean",
                 loss: str = "cosine", object_input: str = "vector", cnn=None,
                 num_threads: int | None = None, random_state: int = 0, progress: bool = True,
                 desc: str = "grounding", **settings):
        """``config`` holds the model's size and training (``training.config.GroundingConfig``,
        the one place their defaults live); ``settings`` change single fields of it
        (``GroundingModel(lr=3e-3)``), checked like a flag. The rest says which model this is
        (``encoder``, ``loss``, ``object_input``, ``cnn``) and how it runs."""
        self.config = replace(config or GroundingConfig(), **settings) if settings else \
            (config or GroundingConfig())
        self.encoder = encoder
        self.loss = loss
        self.object_input = object_input
        self.cnn = cnn
        self.num_threads = num_threads
        self.random_state = random_state
        self.progress = progress
        self.desc = desc

    # ------------------------------------------------------------------ building
    def _check_params(self) -> None:
        if self.encoder not in ("wordmean", "minilm"):
            raise ValueError(f"encoder must be 'wordmean' or 'minilm', got {self.encoder!r}")
        if self.loss not in ("cosine", "infonce"):
            raise ValueError(f"loss must be 'cosine' or 'infonce', got {self.loss!r}")
        if self.object_input not in ("vector", "image"):
            raise ValueError(f"object_input must be 'vector' or 'image', got {self.object_input!r}")
        if self.object_input == "image" and self.cnn is None:
            raise ValueError("object_input='image' needs cnn (an HBEONetConfig)")

    def _build(self, obj_shape: tuple[int, ...], n_attr: int, obj_mean, obj_std,
               table: np.ndarray | None) -> nn.Module:
        c = self.config
        size = (c.hidden, c.embed, n_attr, c.leaky_slope, c.dropout)
        if self.object_input == "vector":
            obj = Branch(Standardize(obj_mean, obj_std), obj_shape[0], *size)
        else:
            from training.object.hbeonet import HBEONet
            obj = Branch(HBEONet(self.cnn, c.hidden), c.hidden, *size)
        if self.encoder == "wordmean":
            text = Branch(WordMean(table), table.shape[1], *size)
        else:
            text = Branch(nn.Identity(), MINILM_DIM, *size)
        return nn.ModuleDict({"object": obj, "text": text})

    def text_inputs(self, texts: list[str]) -> torch.Tensor:
        """What the text branch eats: padded token rows, or cached MiniLM vectors."""
        if self.encoder == "wordmean":
            return torch.from_numpy(self.vocabulary_.ids(list(texts)))
        return torch.from_numpy(self.sentence_vectors_.encode(list(texts)))

    # ------------------------------------------------------------------ fit
    def fit(self, train: GroundingData, dev: GroundingData | None = None,
            vocabulary_texts: list[str] | None = None,
            sentence_vectors: SentenceVectors | None = None,
            log: Callable[[str], None] | None = None,
            input_noise: np.ndarray | None = None) -> "GroundingModel":
        """Train on ``train``; keep the weights of the best dev-loss epoch (last if no dev).

        ``vocabulary_texts`` (default: the training texts) are the sentences whose tokens get
        an embedding row: pass every sentence of the snapshot so that dev and test words keep
        their initial vectors rather than collapsing to UNK. ``sentence_vectors`` is the MiniLM
        cache (encoder='minilm'). ``input_noise`` (per input dimension, vector inputs only) is
        the standard deviation of Gaussian noise added to object inputs in training batches.
        """
        self._check_params()
        saved_threads = torch.get_num_threads()
        # Small MLPs: one thread beats two that wait on each other (on a busy machine, 50x
        # slower); the CNN keeps torch's setting unless told. None: that choice.
        threads = self.num_threads if self.num_threads is not None else \
            (1 if self.object_input == "vector" else 0)
        if threads > 0:
            torch.set_num_threads(threads)
        try:
            self.input_noise_ = None if input_noise is None else \
                torch.as_tensor(np.asarray(input_noise, dtype=np.float32))
            return self._fit(train, dev, vocabulary_texts, sentence_vectors, log or (lambda _: None))
        finally:
            torch.set_num_threads(saved_threads)

    def _fit(self, train, dev, vocabulary_texts, sentence_vectors, log) -> "GroundingModel":
        from dataset.core.progress import Progress
        torch.manual_seed(self.random_state)
        rng = np.random.default_rng(self.random_state)
        if self.encoder == "wordmean":
            self.vocabulary_, table = build_vocabulary(list(vocabulary_texts or train.texts),
                                                       self.config.word_vectors)
        else:
            self.sentence_vectors_ = sentence_vectors or SentenceVectors(None)
            table = None
        inputs = train.inputs if _streamed(train.inputs) else \
            np.asarray(train.inputs, dtype=np.float32)   # images read per batch (issue 35)
        mean = inputs.mean(axis=0) if self.object_input == "vector" else None
        std = inputs.std(axis=0) + 1e-6 if self.object_input == "vector" else None
        self.n_attributes_ = train.labels.shape[1]
        self.module_ = self._build(inputs.shape[1:], self.n_attributes_, mean, std, table)
        opt = torch.optim.Adam(self.module_.parameters(), lr=self.config.lr,
                               weight_decay=self.config.weight_decay, foreach=True)

        tr = _Prepared(self, train)
        dv = _Prepared(self, dev) if dev is not None else None
        dev_batches = list(self._batches(dv, np.random.default_rng(self.random_state + 1))) \
            if dv is not None else []
        self.history_ = {"train_loss": [], "dev_loss": [], "best_epoch": -1,
                         "best_dev_loss": math.inf, "stopped_early": False}
        best, bad = None, 0
        rank, world = _world()
        # The monolithic CNN under torchrun: data-parallel like HBEONet (training.distributed).
        # Every rank draws the same global batches (same seed), takes its share of each
        # (rank_share), and DDP averages the gradients. The vector models stay on one process:
        # small MLPs a second process would only slow down.
        net = self._data_parallel() if world > 1 and self.object_input == "image" else None
        from training.loader import rank_share
        bar = Progress(self.config.max_epochs, self.desc, "epoch",
                       enabled=self.progress and rank == 0)
        for epoch in range(self.config.max_epochs):
            self.module_.train()
            total, count = 0.0, 0
            for batch in self._batches(tr, rng):
                if net is not None:
                    if len(batch[0]) < world:
                        continue   # every rank needs a share (all ranks skip the same batch)
                    batch = tuple(None if b is None else rank_share(b, rank, world)
                                  for b in batch)
                loss = self._loss(tr, batch, noisy=True, net=net)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                total, count = total + loss.item(), count + 1
            if net is not None:
                total = _rank_mean(total)
                _sync_buffers(self.module_)   # BN running statistics: rank 0's on every rank
            self.history_["train_loss"].append(total / max(count, 1))
            dev_loss = self._dev_loss(dv, dev_batches, sharded=net is not None) \
                if dv is not None else math.nan
            self.history_["dev_loss"].append(dev_loss)
            bar.update(train=total / max(count, 1), dev=dev_loss)
            if dv is None:
                continue
            if dev_loss < self.history_["best_dev_loss"] - 1e-6:
                self.history_.update(best_epoch=epoch, best_dev_loss=dev_loss)
                best, bad = copy.deepcopy(self.module_.state_dict()), 0
            else:
                bad += 1
                if bad >= self.config.patience:
                    self.history_["stopped_early"] = True
                    break
        bar.close(f"early stop, best epoch {self.history_['best_epoch']}"
                  if self.history_["stopped_early"] else "")
        if best is not None:
            self.module_.load_state_dict(best)
        log(f"{self.desc}: {len(self.history_['train_loss'])} epochs, best dev loss "
            f"{self.history_['best_dev_loss']:.4f} at epoch {self.history_['best_epoch']}")
        self.module_.eval()
        return self

    def _batches(self, data: "_Prepared", rng: np.random.Generator):
        """Index batches for one epoch: (sentence rows, positive input rows, negative rows)."""
        b = self.config.batch_size
        if self.loss == "cosine":
            order = rng.permutation(len(data.text_object))
            for s in range(0, len(order), b):
                sent = order[s:s + b]
                objs = data.text_object[sent]
                if self.object_input == "image":  # negatives from the batch: half the CNN work
                    yield sent, data.sample_inputs(objs, rng), None
                else:
                    yield sent, data.sample_inputs(objs, rng), data.sample_inputs(
                        data.other_objects(objs, rng), rng)
            return
        # InfoNCE: distinct objects per batch, each anchor next to its nearest neighbour; as
        # many batches as the cosine loss takes, so both see every sentence once per epoch.
        objects = data.objects_with_text
        step = b // 2 if self.config.hard_negatives and data.neighbour is not None else b
        step = min(step, len(objects))
        for _ in range(math.ceil(len(data.text_object) / b)):
            objs = list(rng.choice(objects, size=step, replace=False))
            if step < b:
                objs += [int(data.neighbour[o]) for o in objs]
            objs = np.array(list(dict.fromkeys(objs)))
            if len(objs) < 2:
                continue
            yield data.sample_texts(objs, rng), data.sample_inputs(objs, rng), None

    def _data_parallel(self) -> nn.Module:
        """Both branches as one module whose ``forward`` DistributedDataParallel wraps (it
        synchronises only the gradients of calls through ``forward``)."""
        from torch.nn.parallel import DistributedDataParallel
        return DistributedDataParallel(_Branches(self.module_))

    def _objects(self, data: "_Prepared", rows, noisy: bool):
        x = data.inputs[rows]
        if noisy and getattr(self, "input_noise_", None) is not None:
            x = x + torch.randn_like(x) * self.input_noise_
        return self.module_["object"](x)

    def _loss(self, data: "_Prepared", batch, noisy: bool = False,
              net: nn.Module | None = None) -> torch.Tensor:
        sent, pos, neg = batch
        if net is not None:   # data-parallel: both branches through the wrapper's forward
            text_emb, text_attr, obj_emb, obj_attr = net(data.text_in[sent], data.inputs[pos])
        else:
            text_emb, text_attr = self.module_["text"](data.text_in[sent])
            obj_emb, obj_attr = self._objects(data, pos, noisy)
        labels = data.labels[data.input_object[pos]]
        attr = _masked_bce(text_attr, data.labels[data.text_object[sent]]) + \
            _masked_bce(obj_attr, labels)
        if self.loss == "cosine":
            if neg is None:  # in-batch: each sentence against the next item's image
                neg_emb = obj_emb.roll(1, dims=0)
                other = torch.from_numpy(data.input_object[pos] != np.roll(data.input_object[pos], 1))
                text_neg = text_emb[other]
                neg_emb = neg_emb[other]
            else:
                neg_emb, _ = self._objects(data, neg, noisy)
                text_neg = text_emb
            emb = torch.cat([text_emb, text_neg])
            target = torch.cat([torch.ones(len(text_emb)), -torch.ones(len(text_neg))])
            match = F.cosine_embedding_loss(emb, torch.cat([obj_emb, neg_emb]), target)
        else:
            logits = F.normalize(text_emb, dim=1) @ F.normalize(obj_emb, dim=1).T
            logits = logits / self.config.temperature
            diag = torch.arange(len(sent))
            match = 0.5 * (F.cross_entropy(logits, diag) + F.cross_entropy(logits.T, diag))
        return match + self.config.attr_weight * attr

    @torch.no_grad()
    def _dev_loss(self, data: "_Prepared", batches: list, sharded: bool = False) -> float:
        """Mean loss over the dev batches; ``sharded`` (data-parallel): each rank scores every
        ``world``-th batch with the same weights and the sums are added, so the figure is the
        one a single process with these weights computes."""
        self.module_.eval()
        rank, world = _world() if sharded else (0, 1)
        losses = [self._loss(data, b).item() for b in batches[rank::world]]
        total, n = sum(losses), len(losses)
        if sharded:
            total, n = _rank_sum(total), round(_rank_sum(float(n)))
        return float(total / n) if n else math.nan

    # ------------------------------------------------------------------ use
    def _eval(self) -> None:
        """Evaluation mode, switched only when needed: ``eval()`` walks every submodule, a
        third of a millisecond that a query paid twice (issue 40)."""
        if self.module_.training:
            self.module_.eval()

    @torch.no_grad()
    def embed_texts(self, texts: list[str] | torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
        """(unit-norm embeddings (n, 64), attribute probabilities (n, 6)) of sentences."""
        x = texts if isinstance(texts, torch.Tensor) else self.text_inputs(texts)
        self._eval()
        emb, attr = self.module_["text"](x)
        return F.normalize(emb, dim=1).numpy(), torch.sigmoid(attr).numpy()

    @torch.no_grad()
    def embed_objects(self, inputs: np.ndarray, batch_size: int = 512
                      ) -> tuple[np.ndarray, np.ndarray]:
        """(unit-norm embeddings, attribute probabilities) of BEO vectors or depth inputs."""
        self._eval()
        embs, attrs = [], []
        x = np.asarray(inputs, dtype=np.float32)
        for i in range(0, len(x), batch_size):
            emb, attr = self.module_["object"](torch.from_numpy(x[i:i + batch_size]))
            embs.append(F.normalize(emb, dim=1))
            attrs.append(torch.sigmoid(attr))
        if not embs:
            return np.zeros((0, self.config.embed), np.float32), np.zeros((0, self.n_attributes_))
        return torch.cat(embs).numpy(), torch.cat(attrs).numpy()

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike, meta: dict | None = None) -> None:
        """Weights, hyper-parameters and vocabulary in one file, written atomically."""
        # Flat, as before the config dataclass: older checkpoints load the same way.
        params = {**asdict(self.config), **{k: v for k, v in vars(self).items()
                                            if not k.endswith("_") and k not in ("cnn", "config")}}
        payload = {"format": FORMAT, "params": params, "meta": dict(meta or {}),
                   "cnn": None if self.cnn is None else _plain_config(self.cnn),
                   "n_attributes": self.n_attributes_,
                   "state_dict": {k: v.detach().cpu() for k, v in self.module_.state_dict().items()},
                   "history": self.history_}
        if self.encoder == "wordmean":
            payload["vocabulary"] = {"tokenizer": self.vocabulary_.tokenizer,
                                     "tokens": self.vocabulary_.tokens,
                                     "source": self.vocabulary_.source}
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        torch.save(payload, tmp)
        os.replace(tmp, path)

    @classmethod
    def load(cls, path: str | os.PathLike, sentence_vectors: SentenceVectors | None = None
             ) -> "GroundingModel":
        payload = torch.load(path, map_location="cpu", weights_only=True)
        if payload.get("format") != FORMAT:
            raise ValueError(f"{path} is not a {FORMAT} checkpoint")
        cnn = None
        if payload["cnn"] is not None:
            from training.object.hbeonet import HBEONetConfig
            cnn = HBEONetConfig(**{k: tuple(v) if isinstance(v, list) else v
                                   for k, v in payload["cnn"].items()})
        params = dict(payload["params"])
        own = {f.name for f in fields(GroundingConfig)}
        config = GroundingConfig(**{k: params.pop(k) for k in list(params) if k in own})
        model = cls(config, cnn=cnn, **params)
        model.n_attributes_ = payload["n_attributes"]
        model.history_ = payload["history"]
        state = payload["state_dict"]
        table = None
        if model.encoder == "wordmean":
            v = payload["vocabulary"]
            model.vocabulary_ = Vocabulary(v["tokenizer"], list(v["tokens"]), v["source"])
            table = np.zeros(tuple(state["text.trunk.table.weight"].shape), np.float32)
        else:
            model.sentence_vectors_ = sentence_vectors or SentenceVectors(None)
        if model.object_input == "vector":
            k = state["object.trunk.mean"].shape[0]
            model.module_ = model._build((k,), model.n_attributes_, np.zeros(k), np.ones(k), table)
        else:
            model.module_ = model._build((), model.n_attributes_, None, None, table)
        model.module_.load_state_dict(state)
        model.module_.eval()
        model.meta_ = payload["meta"]
        return model


class _Branches(nn.Module):
    """(text embedding, text attributes, object embedding, object attributes) in one
    ``forward``: what DistributedDataParallel wraps for the monolithic CNN."""

    def __init__(self, module: nn.ModuleDict):
        super().__init__()
        self.branches = module

    def forward(self, text_in: torch.Tensor, obj_in: torch.Tensor):
        return (*self.branches["text"](text_in), *self.branches["object"](obj_in))


def _world() -> tuple[int, int]:
    from training.distributed import world
    return world()


def _rank_sum(value: float) -> float:
    """``value`` summed over the ranks."""
    import torch.distributed as dist
    t = torch.tensor([float(value)], dtype=torch.float64)
    dist.all_reduce(t)
    return t.item()


def _rank_mean(value: float) -> float:
    return _rank_sum(value) / _world()[1]


def _sync_buffers(module: nn.Module) -> None:
    """Rank 0's buffers (BatchNorm's running statistics) on every rank. DDP broadcasts them
    before each forward, so after the last step each rank holds its own update; the dev loss,
    the kept weights and the stored model must be one model on every rank."""
    import torch.distributed as dist
    for b in module.buffers():
        dist.broadcast(b, src=0)


def _plain_config(cfg) -> dict:
    return asdict(cfg)


def _masked_bce(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Mean BCE over the attribute labels that exist (a dropped tie is NaN)."""
    known = ~torch.isnan(labels)
    if not known.any():
        return logits.sum() * 0.0
    return F.binary_cross_entropy_with_logits(logits[known], labels[known])


def _streamed(inputs) -> bool:
    """Whether object inputs are read per batch (``training.loader.CachedInputs``)."""
    return hasattr(inputs, "cache")


class _Prepared:
    """One split as tensors, with the lookups the batch sampler needs."""

    def __init__(self, model: GroundingModel, data: GroundingData):
        self.text_in = model.text_inputs(data.texts)
        self.text_object = data.text_object
        self.inputs = data.inputs if _streamed(data.inputs) else \
            torch.from_numpy(np.ascontiguousarray(data.inputs, dtype=np.float32))
        self.input_object = data.input_object
        self.labels = torch.tensor(np.asarray(data.labels, dtype=np.float32))
        self.rows_of, self._rows = _grouped(self.input_object, len(data.labels))
        self.texts_of, self._texts = _grouped(self.text_object, len(data.labels))
        self.objects_with_text = np.array(sorted(self.texts_of))
        self.object_pool = np.array(sorted(self.rows_of))
        self.neighbour = None
        if model.object_input == "vector" and len(self.objects_with_text) > 2:
            # Nearest other object by the cosine of mean standardised inputs: the hard negative.
            objs = self.objects_with_text
            x = np.stack([data.inputs[self.rows_of[o]].mean(axis=0) for o in objs])
            x = (x - x.mean(axis=0)) / (x.std(axis=0) + 1e-6)
            x /= np.linalg.norm(x, axis=1, keepdims=True) + 1e-12
            sim = x @ x.T
            np.fill_diagonal(sim, -np.inf)
            self.neighbour = dict(zip(objs.tolist(), objs[sim.argmax(axis=1)].tolist()))

    def sample_inputs(self, objects: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return _pick(self._rows, objects, rng)

    def sample_texts(self, objects: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return _pick(self._texts, objects, rng)

    def other_objects(self, objects: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        pool = self.object_pool
        out = pool[rng.integers(0, len(pool), len(objects))]
        same = out == objects
        while same.any() and len(pool) > 1:
            out[same] = pool[rng.integers(0, len(pool), int(same.sum()))]
            same = out == objects
        return out


def _grouped(owner: np.ndarray, n_objects: int) -> tuple[dict, tuple[np.ndarray, np.ndarray]]:
    """Rows per object, as a dict and as a padded (objects, max rows) table with counts."""
    order = np.argsort(owner, kind="stable")
    counts = np.bincount(owner, minlength=n_objects)
    table = np.zeros((n_objects, max(int(counts.max(initial=0)), 1)), dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    slot = np.arange(len(owner)) - np.repeat(starts, counts)
    table[owner[order], slot] = order
    return {int(o): table[o, :counts[o]] for o in np.flatnonzero(counts)}, (table, counts)


def _pick(grouped: tuple[np.ndarray, np.ndarray], objects: np.ndarray,
          rng: np.random.Generator) -> np.ndarray:
    """One random row of each object (vectorised: sampling must not cost more than the step)."""
    table, counts = grouped
    objects = np.asarray(objects, dtype=np.int64)
    return table[objects, (rng.random(len(objects)) * counts[objects]).astype(np.int64)]
