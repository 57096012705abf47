from tsfreq.cli import run

run()
