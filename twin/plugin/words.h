// A space-separated attribute's words, as the plugin's attributes ('sites', 'bem') write them.
#ifndef ELECTROLOCATION_WORDS_H_
#define ELECTROLOCATION_WORDS_H_

#include <string.h>

// Copy the next word of *s (skipping spaces, tabs and newlines) into word (at most size - 1
// characters, NUL-terminated; longer words are cut) and move *s past it.
static inline void next_word(const char** s, char* word, int size) {
  const char* p = *s;
  while (*p == ' ' || *p == '\t' || *p == '\n') p++;
  int len = 0;
  while (p[len] && p[len] != ' ' && p[len] != '\t' && p[len] != '\n') len++;
  int kept = len >= size ? size - 1 : len;
  memcpy(word, p, kept);
  word[kept] = 0;
  *s = p + kept;
}

#endif  // ELECTROLOCATION_WORDS_H_
