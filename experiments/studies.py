"""What the studies of experiments/ share: their last step, run what is missing and then print the tables."""
import os


def run_then_report(args, run, report) -> None:
    """Make the study's output folder (``args.out``), run the runs whose results are missing (``run(args)``) unless
    ``--report`` was given, then print the tables of those that are done (``report(args)``)."""
    os.makedirs(args.out, exist_ok=True)
    if not args.report:
        run(args)
    report(args)
