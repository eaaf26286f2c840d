from mapdb.cli import main

main()
