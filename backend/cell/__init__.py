"""The one work cell this server owns: which backend drives it, the activity slot, the e-stop latch."""
