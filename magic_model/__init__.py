"""MAGiC and its baselines trained from the snare-feat feature store.

Modules: `data` (SNARE dataset over one encoder group of the store), `registry` (each model registered
once: config class, module, recipe), `hparams` (the models' hyper-parameters and their checks), `models`
(MAGiC, ablations, MATCH, zero-shot), `train` (the training loop, top to bottom, with exact resume),
`evaluate` (accuracy, leaderboard predictions), `sweep` (seed sweeps and Welch's t-test comparisons),
`plots` (training curves), `config` (every option of a run), `rundir` (run-directory files).

As the authors' code (rcorona/magic_snare, branch pointe, vlg/snare-master): the pre-LN encoder layer with
dropout on the attention weights and inside the feed-forward only, its layers initialised one by one; training
in the file's order (`--data-order file`, their `shuffle: False`); with `--views K` fewer than stored, evaluation
pools 10 seeded view draws per entry (their dataset repeats the split 10 times); the best epoch is the one with
the best validation accuracy on all entries, and its visual / blind accuracies are reported.

Where this differs from the authors' code (their `models/transformer.py: TransformerClassifier`), on purpose:
- language masking is OR-ed into the padding mask (their code overwrote it, exposing pad tokens),
  and a sequence whose keys would all be hidden keeps its padding mask instead;
- view masking 0.1 and language masking 0.2 are the paper's values (every config of their repository sets 0);
- with `--no-view-context` view masking hides the pooled object token (masks act on the tokens
  that enter the transformer);
- with `--objects M > 2` each training entry draws fresh distractors every epoch (random objects of the split,
  theirs whole pairs of other entries), evaluation entries fixed ones; one-object entries get one fixed second
  object in every split (theirs draw a new one each time an entry is read, also at validation);
- evaluation (views with `--views K`, second objects, distractors) uses `eval_seed`, the same for
  every training seed, so seeds are compared on identical validation data (theirs differ per epoch and seed);
- `--data-order shuffle` is offered besides the authors' order, for comparison.
"""

__all__ = ["Answer", "Grounder"]


def __getattr__(name: str) -> object:
    """`from magic_model import Grounder` imports torch only then: `import magic_model` stays torch-free."""
    if name in __all__:
        from magic_model import grounder

        return getattr(grounder, name)
    raise AttributeError(f"module 'magic_model' has no attribute {name!r}")
