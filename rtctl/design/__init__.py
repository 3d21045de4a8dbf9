"""The offline design: the plant model, LMI synthesis, certification, the gain file and
the synthesize → certify → file workflow. Nothing here runs on the loop's thread."""
