"""The paper's experiments (Sec. VIII), each one command writing PNG and JSON to results/."""
