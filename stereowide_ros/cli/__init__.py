"""The command lines on top of everything: one-line errors (errors.py), flags made from the
parameter table (args.py), ``stereowide-bag`` (bag.py), the demo (demo.py) and the generated
parameter docs (param_docs.py).

May import every other subpackage; nothing imports it except the package's ``__main__`` files."""
