# One device. Precision: bf16 autocast where this machine computes bf16 natively (CPUs with AMX or AVX-512 BF16,
# GPUs of compute capability >= 8.0; 1.4x faster than fp32 on an AMX CPU), fp32 elsewhere (on an AVX2-only CPU bf16
# is emulated: the default's training step is 11x slower); handpose.utils.hardware. trainer.precision=bf16-mixed or
# 32-true chooses yourself.
_target_: lightning.pytorch.Trainer
accelerator: cpu
devices: 1
precision: ${handpose_precision:${.accelerator}}   # departure where it is bf16: the paper states no precision (fp32 assumed)
max_epochs: 10
log_every_n_steps: 10
num_sanity_val_steps: 0
deterministic: false
# trainer.profiler=simple (or advanced, pytorch): where a stage's time goes, hook by hook (training_step, backward,
# optimizer_step, the loader's train_dataloader_next...), written to RUN/<stage>/fit-profile.txt and test-profile.txt.
profiler: null
enable_model_summary: true
