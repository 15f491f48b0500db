"""What train.py and eval.py do, as plain functions of a composed config (`nebp_lightning.cli` gathers them)."""
