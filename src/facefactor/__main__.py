from facefactor.cli.main import entry

entry()
