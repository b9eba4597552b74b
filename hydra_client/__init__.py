"""hydra-nav robot-side thin client; never imports torch."""
