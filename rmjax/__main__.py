from rmjax.cli import main

main()
