// compose-config prints what `docker compose config --format json` prints, made by compose-go, the
// library Docker Compose reads its files with (the version Docker Compose v5.6 uses). It lets
// tests/test_deploy.py check the compose files the way Docker Compose reads them on a machine
// without Docker; `make test` builds it into the virtual environment's bin folder.
//
//	compose-config [-profile NAME]... FILE [FILE...]
//
// As Docker Compose: the project folder is the first file's, its .env is read, the environment
// wins over .env, the later files are laid over the first, the schema of the Compose
// Specification is enforced (an unknown key fails) and the model checked for consistency (a
// dependency on a missing service, an undeclared network or volume). Exit 1 with compose-go's
// message when the files are not a valid project.
package main

import (
	"context"
	"flag"
	"fmt"
	"os"
	"path/filepath"
	"strings"

	"github.com/compose-spec/compose-go/v2/cli"
)

type profiles []string

func (p *profiles) String() string     { return strings.Join(*p, ",") }
func (p *profiles) Set(v string) error { *p = append(*p, v); return nil }

func main() {
	var active profiles
	flag.Var(&active, "profile", "a profile to enable (repeatable)")
	flag.Parse()
	if flag.NArg() == 0 {
		fmt.Fprintln(os.Stderr, "usage: compose-config [-profile NAME]... FILE [FILE...]")
		os.Exit(2)
	}
	dir, err := filepath.Abs(filepath.Dir(flag.Arg(0)))
	if err != nil {
		fail(err)
	}
	opts, err := cli.NewProjectOptions(flag.Args(),
		cli.WithWorkingDirectory(dir),
		cli.WithOsEnv,
		cli.WithEnvFiles(), // the project folder's .env
		cli.WithDotEnv,
		cli.WithProfiles(active),
	)
	if err != nil {
		fail(err)
	}
	project, err := opts.LoadProject(context.Background())
	if err != nil {
		fail(err)
	}
	out, err := project.MarshalJSON()
	if err != nil {
		fail(err)
	}
	os.Stdout.Write(append(out, '\n'))
}

func fail(err error) {
	fmt.Fprintln(os.Stderr, "compose-config:", err)
	os.Exit(1)
}
