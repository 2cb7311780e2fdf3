"""The HuGE trainer: exploration guided by a learned goal selector, GCSL policy learning."""
