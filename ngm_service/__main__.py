from ngm_service.cli import entry

entry()
