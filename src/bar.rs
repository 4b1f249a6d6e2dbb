//! The progress bar of the long library jobs (training, dataset preparation): indicatif's
//! with the cargo feature `cli`, and plain lines on stderr without it, so that the
//! library builds without the CLI's crates and a job's messages still reach the user.
pub(crate) struct Bar {
    #[cfg(feature = "cli")]
    bar: Option<indicatif::ProgressBar>,
}

impl Bar {
    /// A bar of `len` units drawn with indicatif's `template` (`{bar}`, `{pos}`, `{len}`,
    /// `{msg}`...); `show` false: no bar, messages go to stderr as lines.
    pub(crate) fn new(show: bool, len: u64, template: &str) -> Bar {
        #[cfg(feature = "cli")]
        {
            let bar = show.then(|| {
                let b = indicatif::ProgressBar::new(len);
                b.set_style(
                    indicatif::ProgressStyle::with_template(template)
                        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
                        .progress_chars("=> "),
                );
                b
            });
            Bar { bar }
        }
        #[cfg(not(feature = "cli"))]
        {
            let _ = (show, len, template);
            Bar {}
        }
    }

    /// A training bar: `step pos/len`, the message, the ETA.
    pub(crate) fn steps(show: bool, max_steps: u64, step: u64) -> Bar {
        let b = Bar::new(
            show,
            max_steps,
            "{elapsed_precise} [{bar:30}] step {pos}/{len} {msg} ETA {eta}",
        );
        b.set_position(step);
        b
    }

    pub(crate) fn set_position(&self, pos: u64) {
        #[cfg(feature = "cli")]
        if let Some(b) = &self.bar {
            b.set_position(pos);
        }
        let _ = pos;
    }

    pub(crate) fn inc(&self, n: u64) {
        #[cfg(feature = "cli")]
        if let Some(b) = &self.bar {
            b.inc(n);
        }
        let _ = n;
    }

    /// The text after the bar (dropped without one: it changes every step).
    pub(crate) fn set_message(&self, msg: impl FnOnce() -> String) {
        #[cfg(feature = "cli")]
        if let Some(b) = &self.bar {
            b.set_message(msg());
        }
        let _ = msg;
    }

    /// A line above the bar (on stderr without one).
    pub(crate) fn println(&self, msg: impl AsRef<str>) {
        #[cfg(feature = "cli")]
        if let Some(b) = &self.bar {
            b.println(msg.as_ref());
            return;
        }
        eprintln!("{}", msg.as_ref());
    }

    /// Remove the bar.
    pub(crate) fn finish(&self) {
        #[cfg(feature = "cli")]
        if let Some(b) = &self.bar {
            b.finish_and_clear();
        }
    }
}
