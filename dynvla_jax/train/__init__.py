"""Training infrastructure shared by the tokenizer, SFT and RFT stages.

``config``       frozen config dataclasses (OptimConfig, LoopConfig), presets, key=value overrides, CLI.
``optimizer``    AdamW + warm-up/cosine + clipping, weight-decay and freeze masks by parameter path.
``sharding``     the (data, fsdp) device mesh, the parameter rule table, batch placement, multi-host set-up.
``state``        TrainState, abstract init under jit, the pure train step.
``checkpoints``  Orbax CheckpointManager (train_state / params / assets) and the validated params loader.
``metrics``      metrics.jsonl writer, interval reduction, non-finite checks.
``loop``         ``Task`` + ``train(task, optim, loop, workdir)``: the loop every stage runs.
"""
