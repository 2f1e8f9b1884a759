"""What the learner and discriminator hosts share: chunk intake and batch assembly, the update
thread, publishing and checkpoints (`ChunkService`), the learner group, the run's learners."""
