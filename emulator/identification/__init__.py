"""System-identification data, what ``python -m emulator generate`` writes: the plant driven by an excitation,
recorded into the dataset file of docs/contracts.md section 1 (``dataset.py``), and its plot (``plot.py``).
"""

from emulator._lazy import lazy_exports

__all__, __getattr__, __dir__ = lazy_exports(__name__, {
    "dataset": ("EXCITATIONS", "DatasetError", "ExcitationConfig", "generate_dataset", "write_dataset"),
    "plot": ("plot_dataset",),
})
