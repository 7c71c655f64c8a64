"""What kind of network and loss each of the paper's models is (torch-free, for configs and stages).

:func:`model_kind` reads the network a model trains from :func:`posepipe.names.model_network`
(the one rule: re, rg regression; c classification; the other models Bin & Delta, one Delta
network per bin for the ``+`` models) and adds the properties the losses, the data and the
network heads ask about.
"""

from __future__ import annotations

from dataclasses import dataclass

from posepipe.names import DICTIONARY_FREE, MODELS, model_network

# Models whose classification term is the KL divergence to the dictionary's soft labels.
SOFT_LABEL_BASES = ("mx", "mxp")


@dataclass(frozen=True)
class ModelKind:
    name: str
    family: str  # regression | classification | bin-delta
    per_bin: bool  # one Delta network per bin
    base: str  # the model name without "+"

    @property
    def uses_dictionary(self) -> bool:
        return self.name not in DICTIONARY_FREE

    @property
    def uses_soft_labels(self) -> bool:
        return self.base in SOFT_LABEL_BASES


def model_kind(name: str) -> ModelKind:
    if name not in MODELS:
        raise ValueError(f"unknown model {name!r}")
    network = model_network(name)
    per_bin = network == "bin-delta-per-bin"
    return ModelKind(name, "bin-delta" if per_bin else network, per_bin, name.rstrip("+"))
