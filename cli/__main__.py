"""`python -m cli`: the same as the snare-feat console script."""

from cli.app import main

main()
