from tsfreq.cli import main

main()
