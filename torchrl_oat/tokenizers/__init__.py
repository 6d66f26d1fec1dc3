"""Action tokenizers behind one interface (:class:`ChunkTokenizer`): OAT, OAT×, QueST, FASTER, Bin, FAST."""

from torchrl_oat.tokenizers.base import REGISTRY, ChunkTokenizer, load_tokenizer
from torchrl_oat.tokenizers.bin import BinTokenizer
from torchrl_oat.tokenizers.fast import FASTTokenizer
from torchrl_oat.tokenizers.faster import FASTERTokenizer
from torchrl_oat.tokenizers.oat import OATTokenizer, OATxTokenizer
from torchrl_oat.tokenizers.quest import QueSTTokenizer

__all__ = ["REGISTRY", "BinTokenizer", "ChunkTokenizer", "FASTERTokenizer", "FASTTokenizer", "OATTokenizer",
           "OATxTokenizer", "QueSTTokenizer", "load_tokenizer"]
