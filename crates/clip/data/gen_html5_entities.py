#!/usr/bin/env python3
"""Writes html5_entities.tsv next to this script: the WHATWG HTML5 named character references as
Python's `html.entities.html5` lists them (2231 names, with and without the trailing `;`).

Format: one `name<TAB>code points in hex separated by spaces` per line, sorted by name. The Rust
tokenizer's HTML unescaping reads this table (it is data from the HTML standard, not code).
Usage: gen_html5_entities.py
"""

import html.entities
import os

here = os.path.dirname(os.path.abspath(__file__))
with open(os.path.join(here, "html5_entities.tsv"), "w", encoding="ascii", newline="\n") as f:
    for name in sorted(html.entities.html5):
        f.write(name + "\t" + " ".join(f"{ord(c):X}" for c in html.entities.html5[name]) + "\n")
