"""The example's benchmark scenarios: every <name>.yaml beside this file (a metarl.scenarios entry point names this
package)."""
