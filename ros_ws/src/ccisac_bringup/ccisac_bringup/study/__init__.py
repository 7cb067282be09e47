"""The offline study of Sec. VI and the evaluation of recordings (ccisac-paper, ccisac-eval, ccisac-simulate-data)."""
