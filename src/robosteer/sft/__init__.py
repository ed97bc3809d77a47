"""Oracle SFT: dataset builder and trainer."""
