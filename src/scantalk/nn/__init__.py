"""Networks: DiffusionNet (sparse, batched over frames), audio encoders, temporal modules, ScanTalk, checkpoints."""
