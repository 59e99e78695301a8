"""The joint language-shape model on small synthetic data: shapes, losses, early stopping,
persistence, and the text encoders' inputs (GloVe file, MiniLM tokens, cached MiniLM vectors)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from training.language.joint import GroundingData, GroundingModel
from training.language.minilm import SentenceVectors
from training.language.text import build_vocabulary, read_word_vectors

WORDS = [("long", "short"), ("armed", "armless"), ("plush", "flat"), ("curved", "straight"),
         ("big", "small"), ("ornate", "simple")]


@pytest.fixture(autouse=True)
def _one_thread():
    saved = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(saved)


def synthetic(n_objects=60, k=10, seed=0, views=3, sentences=5):
    """Objects whose vectors and sentences both carry six binary attributes."""
    rng = np.random.default_rng(seed)
    labels = rng.integers(0, 2, (n_objects, 6)).astype(np.float32)
    vectors = labels @ rng.normal(size=(6, k)) + 0.1 * rng.normal(size=(n_objects, k))

    def split(objs):
        texts, to = [], []
        for o in objs:
            for _ in range(sentences):
                attrs = rng.choice(6, 3, replace=False)
                texts.append("a " + " ".join(WORDS[a][int(labels[o, a])] for a in attrs) + " couch")
                to.append(o)
        inputs = np.repeat(vectors[objs], views, axis=0)
        inputs = inputs + 0.05 * rng.normal(size=inputs.shape)
        return GroundingData(texts, to, inputs.astype(np.float32), np.repeat(objs, views), labels)
    return split(np.arange(40)), split(np.arange(40, 50)), split(np.arange(50, 60)), vectors


@pytest.fixture(scope="module")
def data():
    return synthetic()


def _fit(train, dev, **kw):
    params = dict(lr=1e-3, max_epochs=40, patience=100, progress=False, random_state=0)
    params.update(kw)
    return GroundingModel(**params).fit(train, dev)


@pytest.mark.parametrize("loss", ["cosine", "infonce"])
def test_each_modality_alone_gives_an_embedding_and_attributes(data, loss):
    train, dev, test, vectors = data
    m = _fit(train, dev, loss=loss, max_epochs=5)
    e, p = m.embed_texts(["a long armless couch", "a small flat couch", "zzz"])
    assert e.shape == (3, 64) and p.shape == (3, 6)
    assert np.allclose(np.linalg.norm(e, axis=1), 1, atol=1e-5) and ((p > 0) & (p < 1)).all()
    e, p = m.embed_objects(vectors[:4])
    assert e.shape == (4, 64) and p.shape == (4, 6)
    hidden = m.module_["object"].hidden[0]
    assert hidden.out_features == 256 and m.module_["text"].hidden[0].out_features == 256
    assert isinstance(m.module_["object"].hidden[1], torch.nn.LeakyReLU)
    assert m.module_["object"].hidden[1].negative_slope == 0.2


@pytest.mark.parametrize("loss", ["cosine", "infonce"])
def test_loss_falls_and_retrieval_beats_chance(data, loss):
    train, dev, test, vectors = data
    m = _fit(train, dev, loss=loss)
    h = m.history_["train_loss"]
    assert h[-1] < 0.7 * h[0]
    # the right object (of 10 test objects) scores highest for most test sentences
    obj_emb, _ = m.embed_objects(vectors[50:60])
    text_emb, text_p = m.embed_texts(test.texts)
    hits = (text_emb @ obj_emb.T).argmax(axis=1) == test.text_object - 50
    assert hits.mean() > 0.3  # chance is 0.1
    # language attribute heads learnt the words
    truth = test.labels[test.text_object]
    assert ((text_p > 0.5) == truth).mean() > 0.65


def test_early_stopping_keeps_the_best_dev_epoch(data):
    train, dev, _, _ = data
    small = GroundingData(train.texts[:30], train.text_object[:30], train.inputs[:18],
                          train.input_object[:18], train.labels)
    m = _fit(small, dev, lr=3e-3, max_epochs=60, patience=8, dropout=0.0)
    h = m.history_
    dev_losses = np.array(h["dev_loss"])
    assert h["best_epoch"] == int(np.argmin(dev_losses))
    assert h["stopped_early"] and len(dev_losses) < 60
    assert h["best_epoch"] < len(dev_losses) - 1  # it overfit, then stopped
    prepared = type(m)._dev_loss  # the restored weights give the best dev loss again
    from training.language.joint import _Prepared
    dv = _Prepared(m, dev)
    batches = list(m._batches(dv, np.random.default_rng(m.random_state + 1)))
    assert prepared(m, dv, batches) == pytest.approx(h["best_dev_loss"], rel=1e-5)


def test_save_and_load_give_the_same_answers(data, tmp_path):
    train, dev, _, vectors = data
    m = _fit(train, dev, max_epochs=3)
    m.save(tmp_path / "m.pt", {"class": "couch"})
    back = GroundingModel.load(tmp_path / "m.pt")
    texts = ["a long armed couch", "a word never seen"]
    assert np.allclose(back.embed_texts(texts)[0], m.embed_texts(texts)[0], atol=1e-6)
    assert np.allclose(back.embed_objects(vectors[:5])[1], m.embed_objects(vectors[:5])[1],
                       atol=1e-6)
    assert back.meta_["class"] == "couch" and back.vocabulary_.tokens == m.vocabulary_.tokens


def test_monolithic_cnn_takes_depth_images():
    from training.object.hbeonet import HBEONetConfig
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 2, (6, 6)).astype(np.float32)
    images = rng.random((12, 2, 32, 32)).astype(np.float32)
    d = GroundingData(["a long couch"] * 6, np.arange(6), images, np.repeat(np.arange(6), 2), labels)
    cnn = HBEONetConfig(image_size=32, conv_widths=(4, 8), fc_sizes=(16,))
    m = GroundingModel(object_input="image", cnn=cnn, max_epochs=2, progress=False).fit(d, d)
    e, p = m.embed_objects(images[:3])
    assert e.shape == (3, 64) and p.shape == (3, 6)


def test_glove_file_initialises_the_word_table(tmp_path):
    glove = tmp_path / "glove.txt"
    glove.write_text("long 1 0 0\nshort -1 0 0\ncouch 0 1 0\narms 0 0 1\nunused 5 5 5\n")
    vocab, table = build_vocabulary(["A long couch", "short, with arms!", "a couch"], str(glove))
    assert vocab.tokenizer == "words" and vocab.source == str(glove)
    row = vocab.index
    assert np.allclose(table[row["long"]], [1, 0, 0]) and np.allclose(table[row["arms"]], [0, 0, 1])
    assert np.allclose(table[row["a"]], 0)           # not in the file: learnt from zero
    assert "unused" not in row                        # only the sentences' words are kept
    ids = vocab.ids(["long couch", "nothing known"])
    assert ids[0].tolist() == [row["long"], row["couch"]] and ids[1].tolist()[:1] == [1]  # UNK
    m = GroundingModel(word_vectors=str(glove))
    assert m.config.word_vectors == str(glove)


def test_glove_loader_names_bad_lines(tmp_path):
    bad = tmp_path / "bad.txt"
    bad.write_text("long 1 0 0\nshort 1 0\n")
    with pytest.raises(ValueError, match=r"bad.txt:2: 2 values, expected 3"):
        read_word_vectors(bad)
    bad.write_text("long 1 x 0\n")
    with pytest.raises(ValueError, match=r"bad.txt:1: values of 'long' are not all numbers"):
        read_word_vectors(bad)
    with pytest.raises(ValueError, match="no such file"):
        read_word_vectors(tmp_path / "missing.txt")


def test_minilm_tokens_initialise_the_word_table_by_default():
    from training.language.text import minilm_token_vectors
    vocab, table = build_vocabulary(["the couch with no arms"])
    index, matrix = minilm_token_vectors()
    assert vocab.tokenizer == "wordpiece" and table.shape[1] == 384
    assert np.allclose(table[vocab.index["couch"]], matrix[index["couch"]])


def test_minilm_vectors_are_cached_per_text(tmp_path):
    first = SentenceVectors(tmp_path / "cache", progress=False)
    a = first.encode(["a long couch", "a short couch", "a long couch"])
    assert a.shape == (3, 384) and first.encoded == 2 and np.allclose(a[0], a[2])
    again = SentenceVectors(tmp_path / "cache", progress=False)
    b = again.encode(["a short couch", "a long couch"])
    assert again.encoded == 0 and again._model is None  # nothing encoded, model never loaded
    assert np.allclose(b, a[[1, 0]])


def test_calibrated_noise_is_the_extra_dev_error():
    from training.language.fit import calibrated_noise
    coeffs = np.zeros((4, 3), np.float32)
    rows = np.array([0, 1, 2, 3])
    train = GroundingData(["a"] * 4, rows, np.array([[1, 0, 2]] * 4, np.float32), rows, np.zeros((4, 6)))
    dev = GroundingData(["a"] * 4, rows, np.array([[3, 0, 1]] * 4, np.float32), rows, np.zeros((4, 6)))
    # dev error^2 (9, 0, 1) minus train error^2 (1, 0, 4), floored at 0
    assert np.allclose(calibrated_noise(train, dev, coeffs), [np.sqrt(8), 0, 0])


def test_input_noise_trains_and_changes_the_fit(data):
    train, dev, _, vectors = data
    quiet = _fit(train, dev, max_epochs=4)
    noisy = GroundingModel(lr=1e-3, max_epochs=4, patience=100, progress=False, random_state=0)
    noisy.fit(train, dev, input_noise=np.full(vectors.shape[1], 0.5, np.float32))
    assert not np.allclose(quiet.embed_objects(vectors[:3])[0], noisy.embed_objects(vectors[:3])[0])


def test_soft_attribute_targets_are_learned_as_probabilities(data):
    """A ':soft' variant's heads learn a rescaled mean rating (here 0.25 / 0.75 by object), not
    a 0/1 label: the object head's probabilities land near the targets, on both sides of 0.5."""
    train, dev, _, vectors = data
    soft = np.where(train.labels > 0.5, 0.75, 0.25).astype(np.float32)
    tr = GroundingData(train.texts, train.text_object, train.inputs, train.input_object, soft)
    dv = GroundingData(dev.texts, dev.text_object, dev.inputs, dev.input_object, soft)
    m = _fit(tr, dv, max_epochs=60, lr=3e-3)
    _, p = m.embed_objects(vectors[:40])
    assert abs(np.median(p[soft[:40] == 0.75]) - 0.75) < 0.1
    assert abs(np.median(p[soft[:40] == 0.25]) - 0.25) < 0.1
