"""The package's version, written here only: setup.py reads this file, and every tools/*.py prints it on
`--version`. Plain Python with no imports, so a tool can load it in an environment without torch."""
__version__ = "0.1.0"


def version_text():
    """What `--version` prints."""
    return f"pcdet_bevmae {__version__}"


def add_version_flag(parser):
    """`--version` on an argparse parser: print `version_text()` and exit 0."""
    parser.add_argument("--version", action="version", version=version_text(),
                        help="print the pcdet_bevmae version and exit")
    return parser


def version_requested(argv):
    """Whether `--version` is among the flags of `argv` (before a --set remainder): for the tools that pass
    their flags on to OpenPCDet's scripts, which have no --version of their own."""
    argv = list(argv)
    if "--set" in argv:
        argv = argv[:argv.index("--set")]
    return "--version" in argv
