"""attacks: the localizer, universal PGD attacks, the phase-modulation defense, studies.

Public API (docs/api.md), imported on first use (torch loads with the first name used):

- `load_localizer(checkpoint, room=None, device="cpu")` -> TrainedLocalizer: frozen model,
  meta (room, bbox, pose grid), learned modulation; `.locate(windows, yaw)` -> (b, 2) [m];
- `AttackProblem.from_checkpoint(checkpoint, split="test", max_samples=0, ...)`: the
  localizer and the clean windows of its room's split (MicSynth);
  `.attack(PGDConfig(beta=..., gamma=...), out=None)` -> AttackResult (clean_rms,
  attacked_rms, amplitudes a/b [Pa at 1 m], speaker [m], per-sample errors);
  `.defend(result, method="fast"|"paper", out=None)` -> DefenseResult (recovered_rms, ...);
- `AttackResult`, `DefenseResult`: what `attack` and `defend` return (figures, amplitudes,
  per-sample errors, the summary written to summary.json);
- `PGDConfig`: the attack's settings (β, γ, basis, target, iterations, ...);
- `pgd_config(beta, gamma, bbox, target_xy=None, **pgd)`: a PGDConfig with the target in
  metres (scaled by the room's bounding box);
- `AttackInputs`, `run_attack`: the same attack on windows/model/transfer of your own;
- `train_localizer(room, out, size="small", order=2, spacing=0.05, norient=32, ...,
  **TrainConfig fields)` -> TrainResult: joint localizer + modulation training in a room
  (`dronesim train`); `prepare_training(...)` -> TrainingSetup: what it trains on;
- `TrainConfig`, `train`: the training settings and the loop on a signal source of your own;
- `error_heatmap`, `sample_errors`: the per-position scaled-RMS map and its metric.

Errors are scaled RMS: positions scaled to [0, 1] by the room's bounding box, sqrt of the
mean over samples and (x, y) of the squared error (attacks.heatmap).
"""

_EXPORTS = {
    "load_localizer": ("attacks.problem", "load_localizer"),
    "TrainedLocalizer": ("attacks.problem", "TrainedLocalizer"),
    "AttackProblem": ("attacks.problem", "AttackProblem"),
    "AttackResult": ("attacks.problem", "AttackResult"),
    "DefenseResult": ("attacks.problem", "DefenseResult"),
    "AttackInputs": ("attacks.problem", "AttackInputs"),
    "run_attack": ("attacks.problem", "run_attack"),
    "PGDConfig": ("attacks.pgd", "PGDConfig"),
    "TrainConfig": ("attacks.train", "TrainConfig"),
    "train_localizer": ("attacks.train_setup", "train_localizer"),
    "prepare_training": ("attacks.train_setup", "prepare_training"),
    "TrainingSetup": ("attacks.train_setup", "TrainingSetup"),
    "pgd_config": ("attacks.problem", "pgd_config"),
    "train": ("attacks.train", "train"),
    "error_heatmap": ("attacks.heatmap", "error_heatmap"),
    "sample_errors": ("attacks.heatmap", "sample_errors"),
}

__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        module, attr = _EXPORTS[name]
        value = getattr(importlib.import_module(module), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'attacks' has no attribute {name!r}")
